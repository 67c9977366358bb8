"""Step 5b: learning from demonstrations, DQfD (Hester et al., "Deep Q-learning from Demonstrations", AAAI 2018).

Beyond the paper (docs/deviations.md, deviation 30): the project's default learner is Alg. 1 plus three parts of
DQfD, all of them here.

1. A demonstration buffer D_E: every agent's transitions of the teacher (`demo_teacher`: the scripted platoon,
   `platoon.scripted`, or the look-ahead planner, `platoon.planner`, the ceiling) on `demo_episodes` episodes of
   their own env seeds (`platoon.evaluation.demo_seeds`), kept for the whole run and never overwritten
   (`demonstrations`). They are deterministic for their scene and settings, so they are cached on disk
   (`demo_key`: the teacher and its budget, the density, the env_config, the seeds, highway-env's version and the
   source of the modules that drive an episode); the runs that need the same ones (NoisyNet-MADQN and MADQN of
   one training seed) compute them once.
2. Pre-training: `demo_pretrain_steps` gradient steps on minibatches of D_E alone before the first env step
   (`platoon.madqn.train` runs them with its own gradient step).
3. After pre-training, the last round(demo_fraction x N_T) rows of every minibatch come from D_E (`mixed_batch`),
   and those rows, and only those, add the large-margin loss of DQfD's Eq. 2 (`margin_loss`):

       J_E(Q) = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E),   l(a_E, a) = margin if a != a_E else 0,

   which is 0 once the demonstrated action a_E leads every other action by at least the margin. The total loss
   of a step is Eq. 8's TD loss over all rows plus the mean of J_E over the demonstration rows (weight 1).

Deviations from DQfD: no n-step return, no L2 term, uniform instead of prioritised replay (the fixed share
demo_fraction stands in for DQfD's demonstration bonus), 5,000 pre-training steps instead of 750,000, and a margin
of 0.05 in the learner's reward_scale units (DQfD: 0.8 on Atari's Q-values). This module needs steps 3-4 only;
`config` is a `platoon.madqn.TrainConfig` (any object with its fields).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

import highway_env
import numpy as np
import torch
from tqdm import tqdm

from platoon.env import ACTIONS, make_env, rollout
from platoon.evaluation import demo_seeds
from platoon.planner import PlannerBudget, planner_policy
from platoon.replay import Batch, ReplayBuffer
from platoon.scripted import scripted_policy

# the modules whose code decides what a demonstration episode is: a change to any of them misses the cache
EPISODE_MODULES = ("rewards", "observation", "vehicles", "scenes", "env", "scripted", "planner")
COLUMNS = ("obs", "action", "reward", "next_obs", "terminated")  # one row per decision, every agent in it


def empty_buffer(config, env) -> ReplayBuffer:
    """D_E before it is filled: room for exactly `demo_episodes` full episodes of `env`'s agents."""
    n_agents, vehicles = env.config["controlled_vehicles"], env.config["vehicles_count"]
    capacity = max(config.demo_episodes * env.config["duration"] * n_agents, 1)
    seeds = demo_seeds(config.seed, config.demo_episodes)
    return ReplayBuffer(capacity, (vehicles, 5), seed=seeds.start, n_actions=len(ACTIONS))


class DemonstrationFileError(ValueError):
    """A cached demonstration file that cannot be read or is not the one its name stands for (one line)."""


def teacher(config):
    """The demonstrations' driver, ``policy(env, obs) -> actions``: the scripted platoon or the planner at its
    budget (`PlannerBudget()`)."""
    return planner_policy(PlannerBudget()) if config.demo_teacher == "planner" else scripted_policy


def demo_key(config) -> dict:
    """What determines a run's demonstrations: who drives them, in which scene, on which env seeds, with which code."""
    folder = Path(__file__).parent
    code = hashlib.sha256(b"".join((folder / f"{m}.py").read_bytes() for m in EPISODE_MODULES)).hexdigest()
    seeds = demo_seeds(config.seed, config.demo_episodes)
    return json.loads(json.dumps({
        "teacher": config.demo_teacher, "budget": asdict(PlannerBudget()) if config.demo_teacher == "planner" else None,
        "density": config.density, "env_config": config.env_config, "seeds": [seeds.start, seeds.stop],
        "highway_env": highway_env.__version__, "code": code}))


def teacher_episodes(config, env) -> dict[str, np.ndarray]:
    """The teacher's decisions on `demo_seeds(config.seed, config.demo_episodes)` -> COLUMNS, stacked: obs and
    next_obs (T, n_agents, V, 5), action, reward and terminated (T, n_agents). The actions are the ones the env
    executed (``info["action"]``)."""
    rows = {c: [] for c in COLUMNS}
    for seed in demo_seeds(config.seed, config.demo_episodes):
        for s in rollout(env, teacher(config), seed):
            for column, value in zip(COLUMNS, (s.obs, s.info["action"], s.info["agents_rewards"], s.next_obs,
                                               np.full(len(s.obs), s.terminated))):
                rows[column].append(np.asarray(value))
    dtypes = (np.float32, np.int64, np.float32, np.float32, bool)
    return {c: np.asarray(rows[c], dtype=t) for c, t in zip(COLUMNS, dtypes)}


def cached_episodes(config, env, cache: str | os.PathLike | None) -> dict[str, np.ndarray]:
    """`teacher_episodes`, read from `<cache>/<hash of demo_key>.npz` when it holds them (loaded without pickle),
    else computed and saved there (atomically); with cache None, computed. A file there that is not what it should
    be raises DemonstrationFileError in one line and is left as it is."""
    if cache is None:
        return teacher_episodes(config, env)
    key = json.dumps(demo_key(config), sort_keys=True)
    path = Path(cache) / f"{hashlib.sha256(key.encode()).hexdigest()[:20]}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as saved:
                episodes, saved_key = {c: saved[c] for c in COLUMNS}, str(saved["key"])
            ok = saved_key == key and len({len(v) for v in episodes.values()}) == 1
        except (OSError, ValueError, KeyError, EOFError) as err:
            raise DemonstrationFileError(f"{path}: not a demonstration file ({type(err).__name__}); delete it to "
                                         "have the demonstrations computed again") from None
        if not ok:
            raise DemonstrationFileError(f"{path}: its demonstrations are not the ones its name stands for; "
                                         "delete it to have them computed again")
        return episodes
    episodes = teacher_episodes(config, env)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # two runs writing it at once each write their own
    np.savez_compressed(partial, key=np.array(key), **episodes)
    os.replace(partial, path)
    return episodes


def fill_demonstrations(demos: ReplayBuffer, config, env, cache: str | os.PathLike | None = None) -> ReplayBuffer:
    """Push every agent's transitions of the teacher (`cached_episodes`) into `demos`, decision by decision."""
    episodes = cached_episodes(config, env, cache)
    for row in zip(*(episodes[c] for c in COLUMNS)):
        demos.push(*row)
    if len(demos) < config.batch_size:
        raise ValueError(f"the {config.demo_episodes} demonstration episodes hold {len(demos)} transitions, fewer "
                         f"than batch_size {config.batch_size}; raise demo_episodes or lower batch_size")
    return demos


def demonstrations(config, cache: str | os.PathLike | None = None) -> ReplayBuffer:
    """D_E of a run's settings, filled: `fill_demonstrations` on a fresh env of the run's scene."""
    env = make_env(config.density, **config.env_config)
    return fill_demonstrations(empty_buffer(config, env), config, env, cache)


def mixed_batch(replay: ReplayBuffer, demos: ReplayBuffer, config) -> tuple[Batch, torch.Tensor]:
    """A minibatch of N_T = batch_size rows, the last k = round(demo_fraction N_T) of them from D_E ->
    (Batch of tensors, is_demo (N_T,) bool)."""
    k = round(config.demo_fraction * config.batch_size)
    parts = [replay.sample(config.batch_size - k).as_tensors(), demos.sample(k).as_tensors()]
    batch = Batch(*(torch.cat(columns) for columns in zip(*parts)))
    return batch, torch.arange(config.batch_size) >= config.batch_size - k


def margin_loss(q_all: torch.Tensor, expert_action: torch.Tensor, margin: float) -> torch.Tensor:
    """J_E per row. q_all (B, 5), expert_action (B,) -> (B,), each >= 0."""
    l_margin = torch.full_like(q_all, margin).scatter(1, expert_action[:, None], 0.0)         # (B, 5): l(a_E, a)
    # J_E = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)
    return (q_all + l_margin).max(dim=1).values - q_all.gather(1, expert_action[:, None]).squeeze(1)  # (B,)


def demo_loss(q_all: torch.Tensor, action: torch.Tensor, is_demo: torch.Tensor, margin: float) -> torch.Tensor:
    """The large-margin term of a mixed minibatch: the mean of J_E over the demonstration rows only (0 if none).
    q_all (B, 5), action (B,), is_demo (B,) bool -> a scalar."""
    if not bool(is_demo.any()):
        return q_all.new_zeros(())
    return margin_loss(q_all[is_demo], action[is_demo], margin).mean()


def pretrain(demos: ReplayBuffer, config, gradient_step, copy_target, progress: bool = True) -> None:
    """DQfD's pre-training: `demo_pretrain_steps` calls of ``gradient_step(batch, is_demo)`` on minibatches of D_E
    alone (every row a demonstration), ζ⁻ <- ζ (``copy_target()``) every N⁻ = target_period steps and at the end."""
    every_row = torch.ones(config.batch_size, dtype=torch.bool)
    for k in tqdm(range(config.demo_pretrain_steps), disable=not progress, desc="pre-training", unit="step",
                  file=sys.stderr):
        gradient_step(demos.sample(config.batch_size).as_tensors(), every_row)
        if (k + 1) % config.target_period == 0:
            copy_target()
    copy_target()
