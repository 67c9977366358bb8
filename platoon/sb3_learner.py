"""Step 6, a reference learner from a library: Stable-Baselines3's DQN on the same scene.

One DQN is shared by the four AVs (parameter sharing, as in step 5): SuperSuit's `pettingzoo_env_to_vec_env_v1`
turns `platoon.pettingzoo_env.parallel_env` into a vector env of 4 agent-envs, so each env step gives SB3 four
transitions, each agent's own observation and local reward (Eq. 1). A run lands in the layout of `study.run_one`:

    config.json          the run's TrainConfig (algo "madqn": plain layers, ε-greedy)
    episodes.csv         episode, return (the mean of the agents' returns, as `train` logs it), steps, wall_s
    untrained_eval.json  the held-out evaluation of the DQN before training
    final_eval.json      the held-out evaluation after training (greedy: deterministic=True), written last
    sb3_model.zip        the trained model (SB3's `model.save`); read back by `load_model`, its weights only

The TrainConfig fields map onto SB3's DQN: lr, gamma, batch_size, buffer_capacity (in agent transitions),
warmup_steps and target_period (env steps, times 4 agent-envs in SB3's count), eps_end, grad_clip; the budget is
episodes x duration env steps (crashes end episodes early, so SB3 sees more episodes than `train` would); ε falls
linearly over the first half of it (SB3's schedule counts steps, ours episodes). SB3 differs from our MADQN in
its loss (Huber), its network (a flat MLP of 192 and 128 units on the flattened V x 5 observation, not Fig. 3's
branches) and its unscaled rewards. An interrupted SB3 run starts over; the sweep skips finished ones.

A model zip is never given to `DQN.load`: SB3 unpickles its `data` entries with cloudpickle, so a crafted zip runs
code. `load_model` builds the run's DQN from its config.json and reads only the zip's `policy.pth`, with
``torch.load(..., weights_only=True)``: tensors, never code.

Optional: `pip install -r requirements-sb3.txt`.
"""
from __future__ import annotations

import csv
import os
import time
import warnings
from dataclasses import asdict

import numpy as np

from platoon.evaluation import TRAIN_SEED_BASE, evaluate
from platoon.madqn import TrainConfig
from platoon.pettingzoo_env import parallel_env
from platoon.runs import CheckpointError, RunLock, write_json

NET_ARCH = [192, 128]  # Fig. 3's concatenated width and hidden layer, as a flat MLP


def policy_of(model):
    """A trained SB3 model as an `evaluate` policy: each agent's observation, greedy."""
    return lambda env, obs: model.predict(obs, deterministic=True)[0]


def build(config: TrainConfig):
    """The vector env of the run's scene and a fresh DQN, seeded: torch, numpy and the action space with
    config.seed, the scene's first episode with TRAIN_SEED_BASE + 10^4 seed (never an evaluation seed)."""
    import supersuit as ss
    from stable_baselines3 import DQN
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecMonitor

    # preset None: config.env_config names the run's whole scene on top of make_env's, as `evaluate` reads it
    env = parallel_env(preset=None, density=config.density, **config.env_config)
    env.reset(seed=TRAIN_SEED_BASE + 10_000 * config.seed)  # later resets continue this env's generator
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    with warnings.catch_warnings():  # SuperSuit's wrapper has no render_mode; SB3 says so
        warnings.simplefilter("ignore", UserWarning)
        vec = VecMonitor(ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3"))
    n = vec.num_envs  # agent-envs: one per AV
    set_random_seed(config.seed)
    vec.action_space.seed(config.seed)
    model = DQN("MlpPolicy", vec, learning_rate=config.lr, buffer_size=config.buffer_capacity,
                learning_starts=config.warmup_steps * n, batch_size=config.batch_size, gamma=config.gamma,
                train_freq=1, gradient_steps=1, target_update_interval=config.target_period * n,
                exploration_fraction=0.5, exploration_initial_eps=config.eps_start,
                exploration_final_eps=config.eps_end, max_grad_norm=config.grad_clip,
                policy_kwargs={"net_arch": NET_ARCH}, device="cpu", verbose=0)
    return model, vec


def load_model(path, config: TrainConfig):
    """The trained model of an SB3 run, safely: a fresh DQN of the run's `config` (`build`) with the policy weights
    of the zip's policy.pth, read with weights_only=True; nothing else in the zip is read. CheckpointError, in one
    line, if the file is no such model or its weights do not fit the run's network."""
    import io
    import zipfile

    import torch

    try:
        with zipfile.ZipFile(path) as archive:
            state = torch.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
        model, _ = build(config)
        model.policy.load_state_dict(state)
    except Exception as err:  # zipfile, torch and load_state_dict raise many kinds for a damaged or crafted file
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(f"{path} is not an SB3 model of its run ({type(err).__name__}: {first[:120]}); "
                              "nothing in it was run") from None
    return model


def run_sb3(run) -> dict:
    """Train (from the start) one run with SB3's DQN, evaluate it and its untrained model on the run's scenes,
    write the run's files (the only writer of its folder: `RunLock`); -> its final_eval dict. `run` is a
    `study.Run` whose config.algo is "madqn"."""
    if run.config.algo != "madqn":
        raise ValueError(f"the sb3-dqn learner is ε-greedy DQN: give algo 'madqn', got {run.config.algo!r}")
    with RunLock(run.folder):
        return _train_sb3(run)


def _train_sb3(run) -> dict:
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    config, scenes = run.config, list(run.scenes)
    torch.set_num_threads(config.torch_threads)
    start = time.perf_counter()
    write_json(run.folder / "config.json", asdict(config))
    model, vec = build(config)
    untrained = evaluate(policy_of(model), config.density, scenes, config.env_config)
    log = run.folder / "episodes.csv"

    class EpisodeLog(BaseCallback):
        """episodes.csv row by row: every agent-env ends its episode on the same step (a crash ends it for all)."""

        def _on_training_start(self):
            self.episode, self.file = 0, open(log, "w", newline="")
            self.writer = csv.DictWriter(self.file, ["episode", "return", "steps", "wall_s"])
            self.writer.writeheader()

        def _on_step(self) -> bool:
            ends = [info["episode"] for info in self.locals["infos"] if "episode" in info]
            if ends:
                self.episode += 1
                self.writer.writerow({"episode": self.episode, "return": float(np.mean([e["r"] for e in ends])),
                                      "steps": int(ends[0]["l"]), "wall_s": round(time.perf_counter() - start, 3)})
                self.file.flush()
            return True

        def _on_training_end(self):
            self.file.close()

    budget = config.episodes * _duration(config)  # env steps: the most `train` could take
    model.learn(total_timesteps=budget * vec.num_envs, callback=EpisodeLog())
    metrics = evaluate(policy_of(model), config.density, scenes, config.env_config)
    with open(log) as f:
        episodes = sum(1 for _ in f) - 1
    metrics |= {"cell": run.cell, "seed": run.seed, "eval_seeds": scenes, "learner": "sb3-dqn",
                "training_episodes": episodes, "train_wall_s": round(time.perf_counter() - start, 1)}
    model.save(run.folder / "sb3_model.tmp.zip")
    os.replace(run.folder / "sb3_model.tmp.zip", run.folder / "sb3_model.zip")
    write_json(run.folder / "untrained_eval.json", untrained | {"eval_seeds": scenes})
    write_json(run.folder / "final_eval.json", metrics)  # written last: its presence marks the run as finished
    return metrics


def _duration(config: TrainConfig) -> int:
    """Decisions per episode in the run's scene."""
    from platoon.env import make_env

    return int(make_env(config.density, **config.env_config).config["duration"])
