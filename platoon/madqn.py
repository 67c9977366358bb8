"""Step 5: NoisyNet-MADQN and the plain MADQN baseline (paper §2.2, §3.2, Fig. 3, Alg. 1, Eq. 8).

One Q-network (Fig. 3) is shared by the four AVs. Each step every agent acts greedily on its own noise sample of
that network (Alg. 1 lines 6-7; line numbers of the compiled paper); the four transitions go to one replay buffer
(line 9); after a warm-up each env step makes one gradient step on a minibatch (lines 10-20) with Eq. 8's loss

    L = E[(y - Q(s, a, ε; ζ))²],   y = r                              if s' is terminal,
                                   y = r + γ max_a' Q(s', a', ε'; ζ⁻)  otherwise,

online noise ε and target noise ε' drawn independently before every gradient step (lines 11-12), and ζ⁻ copied
from ζ every N⁻ steps (lines 21-23). MADQN is the same loop with plain linear layers and ε-greedy exploration.

Deviations (docs/deviations.md; docs/paper.md §2, §6): hyperparameters the paper leaves open are [chen2021]'s or
ours (each field says which); truncation is not terminal, a crash is terminal for all; rewards are scaled by
`reward_scale` in the learner only (Q stays O(1)); ε decays per episode, drawn per agent. Beyond the paper and on
by default (deviation 30): DQfD, step 5b (`platoon.dqfd`); `demo_episodes=0` (the paper preset) is Alg. 1 as
written. Also on by default (deviation 32): the shield teaches, step 5c (`platoon.shield`): line 9 stores the
proposed action and a penalty where a safety layer overrode it. Evaluation is `platoon.evaluation`'s;
checkpoints, logs and resuming are `platoon.runs`'s.
"""
from __future__ import annotations

import contextlib
import copy
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from dataclasses import fields as dataclass_fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from platoon import dqfd, runs, settings, shield
from platoon.env import ACTIONS, make_env
from platoon.evaluation import (PERIODIC_EVAL_SEEDS, TRAIN_SEED_BASE, evaluate, greedy_policy, q_diagnostics,
                                training_seeds)
from platoon.noisy import NoisyLinear, mean_abs_sigma, reset_noise
from platoon.replay import ReplayBuffer
from platoon.scenes import DEFAULT_ENV_CONFIG

ALGOS = ("noisynet", "madqn")
@dataclass
class TrainConfig:
    """Every hyperparameter of a run; source in brackets: paper, [chen2021], or ours."""

    algo: str = "noisynet"
    """"noisynet" (NoisyNet-MADQN) or "madqn" (plain layers + ε-greedy) [paper §4]."""
    density: str = "low"
    """Traffic density "low" | "middle" | "high" [paper Table 1]."""
    episodes: int = 200
    """Training episodes [paper §4]."""
    seed: int = 0
    """Seeds the network, noise, exploration, replay and the training episodes' env seeds [ours]."""
    gamma: float = 0.99
    """Discount γ [chen2021]."""
    lr: float = 5e-4
    """Adam's learning rate [ours; chen2021 uses 1e-3 with RMSprop]."""
    batch_size: int = 128
    """Minibatch N_T of agent transitions [chen2021]."""
    buffer_capacity: int = 100_000
    """Replay capacity N in agent transitions: a whole 200-episode run [ours]."""
    warmup_steps: int = 1_000
    """Env steps before the first gradient step (about 10 episodes) [chen2021: 10 episodes]."""
    target_period: int = 500
    """N⁻: env steps between hard copies ζ⁻ <- ζ [ours]."""
    sigma0: float = 0.02
    """σ0 of the factorised noisy layers, as step 6's safety screen chose [ours]; 0.05 as its exploration screen
    chose, 0.5 before both [fortunato2018]; 0: the noise-free control, σ held at 0 [ours]."""
    eps_start: float = 1.0
    """MADQN: ε at episode 0 [ours]."""
    eps_end: float = 0.0
    """MADQN: ε floor, as step 6's safety screen chose (greedy once it has fallen) [ours]; 0.1 as its exploration
    screen chose, 0.05 before both [chen2021]."""
    eps_decay_episodes: int = 100
    """MADQN: episodes over which ε falls linearly to its floor (half the paper's 200), as both screens kept it
    [ours]."""
    reward_scale: float = 0.01
    """Learner-side reward scale, so Q-values are O(1) [ours]."""
    grad_clip: float = 10.0
    """Max gradient L2 norm [ours]."""
    eval_every: int = 20
    """Greedy evaluation every this many episodes (0: never) [ours; paper Fig. 4]."""
    eval_seeds: tuple[int, ...] = PERIODIC_EVAL_SEEDS
    """Env seeds of the periodic evaluation, never used for training nor held out [ours]."""
    checkpoint_every: int = 5
    """Episodes between checkpoints (and one at the end) [ours]."""
    env_config: dict = field(default_factory=lambda: copy.deepcopy(DEFAULT_ENV_CONFIG))
    """platoon.env config keys on top of make_env's (the paper's); default: the project's scene [ours]."""
    torch_threads: int = 1
    """torch threads: the networks are tiny, runs are parallelised across processes [ours]."""
    demo_episodes: int = 100
    """DQfD (step 5b): the teacher's episodes in the demonstration buffer; 0: none, Alg. 1 [deviation 30]."""
    demo_pretrain_steps: int = 5_000
    """DQfD: gradient steps on the demonstrations alone before the first env step [ours; DQfD: 750,000]."""
    demo_margin: float = 0.05
    """DQfD: the margin l(a_E, a) of J_E, in reward_scale units [ours; DQfD: 0.8 on Atari's Q-values]."""
    demo_fraction: float = 0.5
    """DQfD: share of each minibatch drawn from the demonstrations after pre-training [ours, step 6's second
    choice; DQfD: prioritised replay with a bonus for demonstrations]."""
    demo_teacher: str = "scripted"
    """DQfD: who drives the demonstrations, "scripted" (the scripted platoon) or "planner" (the ceiling) [ours]."""
    store_proposed: bool = True
    """Shield (step 5c): store the action the agent proposed, not the one a safety layer executed [alshiekh2018];
    on as step 6's safety screen chose ("teach"), off before it."""
    veto_penalty: float = 10.0
    """Shield: subtracted from an AV's stored reward when the supervisor vetoes its lane change [krasowski2022];
    the safety screen's choice, 0 before it."""
    gap_keeping_penalty: float = 1.0
    """Shield: subtracted from an AV's stored reward on a decision gap keeping lowers its acceleration [ours]; the
    safety screen's choice, 0 before it."""
    unshielded_episodes: int = 0
    """Shield curriculum: the last this many training episodes are played with both safety layers off [ours]; 0,
    as the safety screen chose (it tried 50)."""

    def __post_init__(self):
        settings.check_config(self, ALGOS)  # every field's type, finiteness and range; ValueError in one line

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """A config from a dict; an unknown key raises, naming the valid ones."""
        names = [f.name for f in dataclass_fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise KeyError(f"unknown TrainConfig key(s) {unknown}; valid keys: {names}")
        return cls(**values)

    @classmethod
    def from_saved(cls, values: dict) -> "TrainConfig":
        """The config of a config.json or checkpoint, also one written by older code (`platoon.runs`)."""
        return cls.from_dict(settings.with_defaults(values, asdict(cls())))


# ----- the Q-network of Fig. 3 --------------------------------------------------------------------------------
class QNetwork(nn.Module):
    """obs (B, V, 5) -> Q (B, 5). Branches: presence (column 0), position (1-2), velocity (3-4), 64 units each."""

    def __init__(self, vehicles: int = 5, n_actions: int = len(ACTIONS), noisy: bool = True, sigma0: float = 0.5):
        super().__init__()
        linear = (lambda p, q: NoisyLinear(p, q, sigma0)) if noisy else nn.Linear
        self.vehicles, self.noisy = vehicles, noisy
        self.presence = linear(vehicles, 64)
        self.position = linear(2 * vehicles, 64)
        self.velocity = linear(2 * vehicles, 64)
        self.hidden = linear(3 * 64, 128)
        self.out = linear(128, n_actions)

    def forward(self, obs: torch.Tensor, noise_per_row: torch.Generator | None = None) -> torch.Tensor:
        """obs (B, V, 5) -> Q (B, 5); with ``noise_per_row``, each row on its own fresh noise sample from it."""
        if obs.dim() != 3 or obs.shape[1:] != (self.vehicles, 5):
            raise ValueError(f"QNetwork expects obs of shape (B, {self.vehicles}, 5), got {tuple(obs.shape)}")
        per_row = noise_per_row if self.noisy else None
        layer = lambda m, x: m(x) if per_row is None else m.forward_per_row(x, per_row)  # noqa: E731
        b = obs.shape[0]
        presence = F.relu(layer(self.presence, obs[:, :, 0]))                   # (B, V) -> (B, 64)
        position = F.relu(layer(self.position, obs[:, :, 1:3].reshape(b, -1)))  # (B, 2V) -> (B, 64)
        velocity = F.relu(layer(self.velocity, obs[:, :, 3:5].reshape(b, -1)))  # (B, 2V) -> (B, 64)
        h = F.relu(layer(self.hidden, torch.cat([presence, position, velocity], dim=1)))  # (B, 192) -> (B, 128)
        return layer(self.out, h)                                                # (B, 5)


def q_network(config: TrainConfig) -> QNetwork:
    """The Q-network of Fig. 3 for a run's settings (V from its env_config), freshly initialised. With σ0 = 0, the
    noise-free control, σ stays 0: a learned σ would grow back, its gradient ε ⊙ ∂L/∂w is not 0 (Eq. 6-7)."""
    net = QNetwork(config.env_config.get("vehicles_count", 5), noisy=config.algo == "noisynet", sigma0=config.sigma0)
    for name, parameter in net.named_parameters():
        parameter.requires_grad_(not (name.endswith("_sigma") and config.sigma0 == 0))
    return net


def untrained_network(config: TrainConfig) -> QNetwork:
    """The network ``train(config)`` starts from (torch seeded with ``config.seed``; its global generator kept)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        return q_network(config)


def load_network(path: str | os.PathLike) -> tuple[QNetwork, TrainConfig]:
    """The trained Q-network of a network.pt or checkpoint.pt (read safely) -> (QNetwork in train mode, config)."""
    state = runs.load_checkpoint(path)
    try:
        config = TrainConfig.from_saved(state["config"])
        make_env(config.density, **config.env_config)  # its scene's keys and values are checked here
        q_net = q_network(config)
        q_net.load_state_dict(state["q_net"])
    except (KeyError, ValueError, TypeError, RuntimeError) as err:  # RuntimeError: tensors of the wrong shapes
        first = (str(err.args[0] if isinstance(err, KeyError) else err).strip().splitlines() or ["?"])[0]
        raise runs.CheckpointError(f"{path} is not a network this code can load: {first[:160]}") from None
    return q_net, config


# ----- acting (Alg. 1 lines 6-7) ------------------------------------------------------------------------------
def epsilon(config: TrainConfig, episode: int) -> float:
    """MADQN's ε in episode 0, 1, ...: linear from eps_start to eps_end over eps_decay_episodes, then flat (in
    episodes: early episodes crash after ~15 steps, so a schedule in steps would keep ε near 1 for most of a run)."""
    frac = min(episode / config.eps_decay_episodes, 1.0)
    return config.eps_start + frac * (config.eps_end - config.eps_start)


@torch.no_grad()
def act(q_net: QNetwork, obs: np.ndarray, config: TrainConfig, episode: int, rng: np.random.Generator,
        noise: torch.Generator) -> np.ndarray:
    """One action per agent. obs (n_agents, V, 5) -> (n_agents,) int64."""
    x = torch.as_tensor(obs)
    if q_net.noisy:
        # ξ_i ~ ε: each agent acts on its own noise sample of the shared network, all agents in one pass
        return q_net(x, noise_per_row=noise).argmax(dim=1).numpy()
    greedy = q_net(x).argmax(dim=1).numpy()
    explore = rng.random(len(obs)) < epsilon(config, episode)  # each agent draws its own ε-greedy choice
    return np.where(explore, rng.integers(0, len(ACTIONS), len(obs)), greedy).astype(np.int64)


# ----- the TD target and the gradient step (Alg. 1 lines 10-23, Eq. 8) -----------------------------------------
def td_target(target_net: QNetwork, reward: torch.Tensor, next_obs: torch.Tensor, terminated: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """y = r at a terminal s', else r + γ max_a' Q(s', a', ε'; ζ⁻)  (Alg. 1 lines 14-18). -> (B,)"""
    with torch.no_grad():
        best = target_net(next_obs).max(dim=1).values  # (B, 5) -> (B,)
        return reward + gamma * (1.0 - terminated) * best


def update_target(q_net: QNetwork, target_net: QNetwork) -> None:
    """ζ⁻ <- ζ: the target network becomes a copy of the online network (Alg. 1 lines 21-23)."""
    target_net.load_state_dict(q_net.state_dict())


def learn(q_net: QNetwork, target_net: QNetwork, optimizer: torch.optim.Optimizer, batch, config: TrainConfig,
          noise: torch.Generator, is_demo: torch.Tensor | None = None) -> float:
    """One gradient step on Eq. 8 (Alg. 1 lines 10-20) -> the loss. With ``is_demo`` (B,) bool, the rows that are
    demonstrations add DQfD's large-margin loss (step 5b, `dqfd.demo_loss`)."""
    if q_net.noisy:
        reset_noise(q_net, noise)       # ξ ~ ε for the online network (line 11)
        reset_noise(target_net, noise)  # ξ' ~ ε for the target network (line 12), independently
    y = td_target(target_net, batch.reward * config.reward_scale, batch.next_obs, batch.terminated,
                  config.gamma)                                                            # (B,)
    q_all = q_net(batch.obs)                                                               # (B, 5)
    q = q_all.gather(1, batch.action[:, None]).squeeze(1)                                 # (B,)
    # L = mean_j (y_j - Q(s_j, a_j, ε; ζ))²  (Eq. 8)
    loss = F.mse_loss(q, y)
    if is_demo is not None:
        loss = loss + dqfd.demo_loss(q_all, batch.action, is_demo, config.demo_margin)
    optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(q_net.parameters(), config.grad_clip)
    optimizer.step()
    return loss.detach().item()


def episode_row(q_net, config: TrainConfig, episode: int, seen: np.ndarray, probe: torch.Generator, ret: float,
                local: np.ndarray, info: dict, losses: list[float]) -> dict:
    """A training episode's row of episodes.csv (without its steps and wall time): its return, each AV's mean local
    reward `local` (n_agents,), the last info's metrics, the mean loss, the exploration (NoisyNet: mean |σ|; MADQN:
    ε), and the Q-values of the states it saw, `seen` (steps * n_agents, V, 5), read once at its end by the network
    it ended with (`q_diagnostics`)."""
    gaps, spreads = q_diagnostics(q_net, seen, probe)  # (steps * n_agents,) each
    return {"episode": episode, "return": ret, **{f"r_av{i}": float(r) for i, r in enumerate(local)},
            "crashed": int(info["crashed"]), "overtakes": info["overtakes"], "mean_speed": info["mean_speed"],
            "cohesion": info["cohesion"], "mean_loss": float(np.mean(losses)) if losses else np.nan,
            "exploration": mean_abs_sigma(q_net) if q_net.noisy else epsilon(config, episode - 1),
            "action_gap": float(np.median(gaps)), "q_noise": float(np.mean(spreads))}


# ----- the training loop (Alg. 1) ----------------------------------------------------------------------------
def train(config: TrainConfig | None = None, out_dir: str | os.PathLike | None = None, progress: bool = True,
          demo_cache: str | os.PathLike | None = None) -> dict:
    """Run Alg. 1 for ``config.episodes`` episodes, resuming from ``out_dir/checkpoint.pt`` if there is one (``out_dir``
    None: nothing is written; one writer at a time, `runs.RunLock`) -> {"config", "episodes" (rows), "evals" (rows),
    "q_net", "out_dir"}. DQfD's demonstrations are read from (or saved to) the folder `demo_cache` (None: computed)."""
    config = config or TrainConfig()
    torch.set_num_threads(config.torch_threads)
    out = runs.writable_folder(out_dir) if out_dir is not None else None
    torch.manual_seed(config.seed)
    env = make_env(config.density, **config.env_config)
    envs = shield.curriculum_envs(config, env)  # {layers on: env, off: its unshielded twin (step 5c)}
    n_agents, vehicles = env.config["controlled_vehicles"], env.config["vehicles_count"]
    q_net, target_net = q_network(config), q_network(config)  # q_net is what `untrained_network(config)` gives
    update_target(q_net, target_net)
    optimizer = torch.optim.Adam(q_net.parameters(), lr=config.lr, fused=True)  # fused: one kernel, 2-3x faster
    replay = ReplayBuffer(config.buffer_capacity, (vehicles, 5), seed=config.seed, n_actions=len(ACTIONS))  # line 1
    rng = np.random.default_rng(config.seed)            # ε-greedy draws
    noise = torch.Generator().manual_seed(config.seed)  # every noise sample ξ
    probe = torch.Generator().manual_seed(TRAIN_SEED_BASE + config.seed)  # q_diagnostics' samples: ξ stays as it was
    demos = dqfd.empty_buffer(config, env) if config.demo_episodes else None  # D_E, filled below or by the resume
    counters, episodes_log, evals_log = {"episode": 0, "step": 0, "gradient_steps": 0}, [], []
    ckpt, fields = out / "checkpoint.pt" if out else None, runs.episode_fields(n_agents)
    parts = lambda: {"q_net": q_net, "target_net": target_net, "optimizer": optimizer, "replay": replay,  # noqa: E731
                     "rng": rng, "noise": noise, "probe": probe, "demos": demos}  # what a checkpoint restores
    with runs.RunLock(out) if out else contextlib.nullcontext():  # one writer per run folder
        if ckpt and ckpt.exists():  # resume; a checkpoint of other settings is refused before anything is written
            counters, episodes_log, evals_log = runs.resume(ckpt, config, parts(), TrainConfig.from_saved)
        elif demos is not None:  # DQfD (step 5b): the demonstrations, then pre-training on them alone
            dqfd.fill_demonstrations(demos, config, make_env(config.density, **config.env_config), demo_cache)
            step = lambda batch, is_demo: learn(q_net, target_net, optimizer, batch, config, noise, is_demo)  # noqa: E731
            dqfd.pretrain(demos, config, step, lambda: update_target(q_net, target_net), progress)
            if out:  # the network imitation alone gives, before any RL
                runs.write_atomically(out / "pretrained.pt", {"config": asdict(config), "q_net": q_net.state_dict()})
        if out:
            runs.start_logs(out, asdict(config), fields, episodes_log, evals_log)
        seeds = training_seeds(config.seed, config.episodes)
        wall0 = time.perf_counter() - (episodes_log[-1]["wall_s"] if episodes_log else 0.0)
        bar = tqdm(total=config.episodes, initial=counters["episode"], disable=not progress, desc=config.algo,
                   unit="ep", file=sys.stderr)
        while counters["episode"] < config.episodes:  # line 2: for each episode
            env = envs[shield.layers_on(config, counters["episode"])]
            obs, info = env.reset(seed=seeds[counters["episode"]])
            ret, local, losses, steps, seen = 0.0, np.zeros(n_agents), [], 0, []
            while True:  # line 4: for each step
                seen.append(obs)
                action = act(q_net, obs, config, counters["episode"], rng, noise)  # lines 6-7
                next_obs, reward, terminated, truncated, info = env.step(action)  # line 8
                # line 9: the n agents' transitions (the executed actions; step 5c: or the proposed, and a shield
                # penalty); a crash ends the episode for all, truncation is not terminal
                replay.push(obs, *shield.stored(action, info, config), next_obs, np.full(n_agents, terminated))
                obs, ret, local = next_obs, ret + reward, local + info["agents_rewards"]
                counters["step"], steps = counters["step"] + 1, steps + 1
                if counters["step"] > config.warmup_steps and len(replay) >= config.batch_size:  # lines 10-20
                    batch, is_demo = ((replay.sample(config.batch_size).as_tensors(), None) if demos is None
                                      else dqfd.mixed_batch(replay, demos, config))
                    losses.append(learn(q_net, target_net, optimizer, batch, config, noise, is_demo))
                    counters["gradient_steps"] += 1
                if counters["step"] % config.target_period == 0:  # lines 21-23: ζ⁻ <- ζ every N⁻ steps
                    update_target(q_net, target_net)
                if terminated or truncated:
                    break
            counters["episode"] += 1
            row = episode_row(q_net, config, counters["episode"], np.concatenate(seen), probe, ret, local / steps, info,
                              losses) | {"steps": steps, "wall_s": round(time.perf_counter() - wall0, 3)}
            episodes_log.append(row)
            if out:
                runs.append_row(out / "episodes.csv", fields, row)
            if config.eval_every and counters["episode"] % config.eval_every == 0:
                metrics = evaluate(greedy_policy(q_net), config.density, config.eval_seeds, config.env_config)
                eval_row = {"episode": counters["episode"], "step": counters["step"],
                            **{k: metrics[k] for k in runs.EVAL_FIELDS[2:]}}
                evals_log.append(eval_row)
                if out:
                    runs.append_row(out / "evals.csv", runs.EVAL_FIELDS, eval_row)
            if ckpt and (counters["episode"] % config.checkpoint_every == 0 or counters["episode"] == config.episodes):
                runs.save_checkpoint(ckpt, asdict(config), counters, parts(), episodes_log, evals_log)
            bar.update(1)
            bar.set_postfix(ret=f"{ret:.0f}", crashes=sum(r["crashed"] for r in episodes_log))
        bar.close()
        return {"config": config, "episodes": episodes_log, "evals": evals_log, "q_net": q_net, "out_dir": out}
