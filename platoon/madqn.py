"""Step 5: NoisyNet-MADQN and the plain MADQN baseline (paper §2.2, §3.2, Fig. 3, Alg. 1, Eq. 8).

Line numbers of Alg. 1 are those of the compiled paper (25 lines: `else` and `end` lines are numbered too).
One Q-network (Fig. 3) is shared by the four AVs. Each step, every agent acts greedily on its own noise sample
of that network (Alg. 1 lines 6-7); the four transitions go to one replay buffer (line 9); after a warm-up, each
environment step makes one gradient step on a minibatch (lines 10-20) with the loss of Eq. 8,

    L = E[(y - Q(s, a, ε; ζ))²],   y = r                              if s' is terminal,
                                   y = r + γ max_a' Q(s', a', ε'; ζ⁻)  otherwise,

online noise ε and target noise ε' drawn independently before every gradient step (lines 11-12), and the target
network ζ⁻ copied from ζ every N⁻ steps (lines 21-23). MADQN is the same loop with plain linear layers and
ε-greedy exploration.

Decisions and deviations (docs/deviations.md; docs/paper.md §2, §6):
- Network (Fig. 3): presence (V), position (x, y: 2V) and velocity (vx, vy: 2V) branches of 64 units, concatenated
  (192) into 128, then 5 Q-values; every linear layer noisy for NoisyNet-MADQN.
- Hyperparameters the paper does not give come from [chen2021] or are ours; each `TrainConfig` field says which.
- Time-limit truncation is not terminal: the target bootstraps through it. An episode ended by a crash is terminal
  for every agent (the joint state is terminal).
- Rewards are multiplied by `reward_scale` (0.01) inside the learner only, so Q-values stay O(1); every log and
  evaluation reports the env's unscaled reward.
- MADQN's ε decays with the episode count (linearly, 1 -> 0.05 over 100 episodes); each agent draws its own
  ε-greedy choice. None of the bugs of [chen2021]'s code (docs/paper.md §6) are copied.
- Greedy evaluation uses the mean network (NoisyNet) or ε = 0 (MADQN), on seeds never used for training.
- Beyond the paper, on by default since issue 14 (docs/deviations.md 30): DQfD. Before Alg. 1 starts, 100 episodes
  of the scripted platoon fill a demonstration buffer, and `demo_pretrain_steps` gradient steps learn from them
  alone; afterwards half of every minibatch is demonstrations, whose rows add the large-margin loss
  J_E = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E). `demo_episodes=0` (the paper preset) is Alg. 1 as written.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from platoon.env import ACTIONS, DEFAULT_ENV_CONFIG, DENSITIES, PAPER_ENV_CONFIG, make_env, scripted_actions
from platoon.noisy import NoisyLinear, mean_abs_sigma, reset_noise
from platoon.replay import ReplayBuffer

ALGOS = ("noisynet", "madqn")
TRAIN_SEED_BASE = 1_000_000  # training episode e of seed s uses env seed 1e6 + 1e4 s + e: never an eval seed
DEMO_SEED_OFFSET = 5_000  # demonstration episode k of seed s uses env seed 1e6 + 1e4 s + 5000 + k (DQfD option)
# DEFAULT_ENV_CONFIG, the project's scene and reward (step 6's study, docs/deviations.md, deviation 17), and
# PAPER_ENV_CONFIG, the paper's, are defined in platoon.env (step 3), which the PettingZoo wrapper shares. make_env's
# own defaults stay the paper's, so every run's config.json names each deviation.
# Named settings, as TrainConfig fields on top of the defaults. "paper": the paper-literal setting (its scene, the
# literal r_h, no AV safety layer, 200 episodes), spelled out so that it stays reproducible when defaults change.
# "dqfd-20": the default of issue 14's first choice (20 demonstration episodes, a quarter of each minibatch).
PRESETS = {
    "default": {},
    "paper": {"episodes": 200, "demo_episodes": 0, "env_config": PAPER_ENV_CONFIG},
    "dqfd-20": {"demo_episodes": 20, "demo_fraction": 0.25},
}


def merge(values: dict, overrides: dict | None) -> dict:
    """`values` updated by `overrides`; nested dicts (env_config, its reward) merge key by key. A missing
    env_config in `values` stands for the default, DEFAULT_ENV_CONFIG."""
    def deep(base: dict, new: dict) -> dict:
        return {**base, **{k: deep(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
                           for k, v in new.items()}}

    values = {**values}
    if overrides and "env_config" in overrides:
        values.setdefault("env_config", DEFAULT_ENV_CONFIG)
    return deep(values, overrides or {})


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
    """Learning rate [ours; chen2021 uses 1e-3 with RMSprop]."""
    optimizer: str = "adam"
    """"adam" or "rmsprop" [ours; chen2021: rmsprop]."""
    batch_size: int = 128
    """Minibatch N_T of agent transitions [chen2021]."""
    buffer_capacity: int = 100_000
    """Replay capacity in agent transitions: a whole 200-episode run [ours]."""
    warmup_steps: int = 1_000
    """Env steps before the first gradient step (about 10 episodes) [chen2021: 10 episodes]."""
    target_period: int = 500
    """N⁻: env steps between hard copies ζ⁻ <- ζ [ours]."""
    sigma0: float = 0.5
    """σ0 of the factorised noisy layers [fortunato2018]."""
    per_agent_noise: str = "batched"
    """NoisyNet acting, each agent on its own noise sample: "batched" (one pass) or "loop" (one per agent); or
    "shared", one sample for the whole platoon (a deviation; issue 14) [ours]."""
    noise_hold: int = 1
    """NoisyNet acting: steps each acting sample is held (1: a new one every step, Alg. 1 line 6; 100: one per
    episode; > 1 is a deviation; issue 14) [ours]."""
    eps_start: float = 1.0
    """MADQN: ε at step 0 [ours]."""
    eps_end: float = 0.05
    """MADQN: ε floor [chen2021]."""
    eps_decay_episodes: int = 100
    """MADQN: episodes over which ε falls linearly to its floor (half the paper's 200) [ours]."""
    reward_scale: float = 0.01
    """Learner-side reward scale, so Q-values are O(1) [ours]."""
    grad_clip: float = 10.0
    """Max gradient L2 norm [ours]."""
    eval_every: int = 20
    """Greedy evaluation every this many episodes (0: never) [ours; paper Fig. 4]."""
    eval_seeds: tuple[int, ...] = (100, 101, 102, 103, 104)
    """Env seeds of the evaluation episodes, never used for training [ours]."""
    checkpoint_every: int = 5
    """Episodes between checkpoints (and one at the end) [ours]."""
    env_config: dict = field(default_factory=lambda: copy.deepcopy(DEFAULT_ENV_CONFIG))
    """platoon.env config keys on top of make_env's (the paper's); default: the study's scene [ours, issue 8]."""
    torch_threads: int = 1
    """torch threads: the networks are tiny, runs are parallelised across processes [ours]."""
    double: bool = False
    """Double DQN targets: the online network picks a', the target network values it [deviation; issue 14]."""
    dueling: bool = False
    """A dueling head, Q = V + A - mean(A), on Fig. 3's 128 hidden units [deviation; issue 14]."""
    loss: str = "mse"
    """"mse" (Eq. 8) or "huber" (SB3's DQN loss) [deviation when huber; issue 14]."""
    network: str = "fig3"
    """"fig3" (Fig. 3's three branches) or "flat" (one MLP of 192 and 128 units on the flattened V x 5
    observation, as SB3's) [deviation when flat; issue 14]."""
    eps_decay_steps: int = 0
    """MADQN: if > 0, ε falls over this many env steps (SB3's schedule) instead of eps_decay_episodes [deviation;
    issue 14]."""
    demo_episodes: int = 100
    """DQfD (Hester et al., AAAI 2018), beyond the paper: scripted-platoon episodes played before training on seeds
    of their own (`demo_seeds`), kept in a demonstration buffer for the whole run; 0: none (Alg. 1) [deviation 30;
    on by default since issue 14's choice, 100 since its second]."""
    demo_pretrain_steps: int = 5_000
    """DQfD: gradient steps on the demonstrations alone before the first env step [ours; DQfD: 750,000]."""
    demo_margin: float = 0.05
    """DQfD: the margin l(a_E, a) of the large-margin loss J_E, in reward_scale units [ours; DQfD: 0.8 on
    Atari's Q-values, about 50 times ours]."""
    demo_fraction: float = 0.5
    """DQfD: share of each minibatch drawn from the demonstrations after pre-training [ours, issue 14's second
    choice; DQfD: prioritised replay with a bonus for demonstrations]."""

    def __post_init__(self):
        self.eval_seeds = tuple(int(s) for s in self.eval_seeds)
        if not isinstance(self.env_config, dict):
            raise ValueError(f"env_config must be a JSON object of platoon.env keys such as {{\"duration\": 20}}, "
                             f"got {self.env_config!r}")
        checks = [
            (self.algo in ALGOS, f"algo must be one of {ALGOS}, got {self.algo!r}"),
            (self.density in DENSITIES, f"density must be one of {list(DENSITIES)}, got {self.density!r}"),
            (self.episodes > 0, f"episodes must be > 0, got {self.episodes}"),
            (0 < self.gamma <= 1, f"gamma must be in (0, 1], got {self.gamma}"),
            (self.lr > 0, f"lr must be > 0, got {self.lr}"),
            (self.optimizer in ("adam", "rmsprop"), f"optimizer must be 'adam' or 'rmsprop', got {self.optimizer!r}"),
            (self.batch_size > 0, f"batch_size must be > 0, got {self.batch_size}"),
            (self.batch_size <= self.buffer_capacity,
             f"batch_size ({self.batch_size}) must not exceed buffer_capacity ({self.buffer_capacity})"),
            (self.warmup_steps >= 0, f"warmup_steps must be >= 0, got {self.warmup_steps}"),
            (self.target_period > 0, f"target_period must be > 0, got {self.target_period}"),
            (self.sigma0 >= 0, f"sigma0 must be >= 0, got {self.sigma0}"),
            (self.per_agent_noise in ("batched", "loop", "shared"),
             f"per_agent_noise must be 'batched', 'loop' or 'shared', got {self.per_agent_noise!r}"),
            (self.noise_hold >= 1, f"noise_hold must be >= 1, got {self.noise_hold}"),
            (self.loss in ("mse", "huber"), f"loss must be 'mse' or 'huber', got {self.loss!r}"),
            (self.network in ("fig3", "flat"), f"network must be 'fig3' or 'flat', got {self.network!r}"),
            (self.eps_decay_steps >= 0, f"eps_decay_steps must be >= 0, got {self.eps_decay_steps}"),
            (0 <= self.demo_episodes <= DEMO_SEED_OFFSET,
             f"demo_episodes must be in [0, {DEMO_SEED_OFFSET}], got {self.demo_episodes}"),
            (self.demo_episodes == 0 or self.episodes <= DEMO_SEED_OFFSET,
             f"with demonstrations, episodes must be <= {DEMO_SEED_OFFSET} (their env seeds follow the training "
             f"episodes'), got {self.episodes}"),
            (self.demo_pretrain_steps >= 0, f"demo_pretrain_steps must be >= 0, got {self.demo_pretrain_steps}"),
            (self.demo_margin >= 0, f"demo_margin must be >= 0, got {self.demo_margin}"),
            (0 < self.demo_fraction < 1, f"demo_fraction must be in (0, 1), got {self.demo_fraction}"),
            (0 <= self.eps_end <= self.eps_start <= 1, f"need 0 <= eps_end <= eps_start <= 1, got "
                                                       f"{self.eps_end}, {self.eps_start}"),
            (self.eps_decay_episodes > 0, f"eps_decay_episodes must be > 0, got {self.eps_decay_episodes}"),
            (self.reward_scale > 0, f"reward_scale must be > 0, got {self.reward_scale}"),
            (self.grad_clip > 0, f"grad_clip must be > 0, got {self.grad_clip}"),
            (self.eval_every >= 0, f"eval_every must be >= 0, got {self.eval_every}"),
            (self.checkpoint_every > 0, f"checkpoint_every must be > 0, got {self.checkpoint_every}"),
            (not (set(self.eval_seeds) & set(training_seeds(self))),
             "eval_seeds overlap the training episodes' seeds"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """A config from a dict; an unknown key raises, naming the valid ones."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise KeyError(f"unknown TrainConfig key(s) {unknown}; valid keys: {names}")
        return cls(**values)


# What a field that a saved config lacks meant when it was written: fields whose default is now on (issue 14's choice).
ABSENT_MEANS = {"demo_episodes": 0}


def with_defaults(values: dict) -> dict:
    """A saved config (config.json, a checkpoint's) with the fields added since it was written filled in with their
    defaults, which keep the behaviour it was trained with (e.g. `double`, `dueling`: off)."""
    return {**asdict(TrainConfig()), **ABSENT_MEANS, **values}


def training_seeds(config: TrainConfig) -> range:
    """Env seeds of the training episodes 0 .. episodes-1."""
    start = TRAIN_SEED_BASE + 10_000 * config.seed
    return range(start, start + config.episodes)


def demo_seeds(config: TrainConfig) -> range:
    """Env seeds of the demonstration episodes 0 .. demo_episodes-1 (DQfD option): after the training episodes'."""
    start = TRAIN_SEED_BASE + 10_000 * config.seed + DEMO_SEED_OFFSET
    return range(start, start + config.demo_episodes)


# ----- the Q-network of Fig. 3 --------------------------------------------------------------------------------
class QNetwork(nn.Module):
    """obs (B, V, 5) -> Q (B, 5). Branches: presence (column 0), position (1-2), velocity (3-4), 64 units each."""

    def __init__(self, vehicles: int = 5, n_actions: int = len(ACTIONS), noisy: bool = True, sigma0: float = 0.5,
                 dueling: bool = False, flat: bool = False):
        super().__init__()
        linear = (lambda p, q: NoisyLinear(p, q, sigma0)) if noisy else nn.Linear
        self.vehicles, self.noisy, self.dueling, self.flat = vehicles, noisy, dueling, flat
        if flat:  # SB3's MlpPolicy shape: the flattened V x 5 observation -> 192 -> 128 (a deviation from Fig. 3)
            self.first = linear(5 * vehicles, 3 * 64)
        else:
            self.presence = linear(vehicles, 64)
            self.position = linear(2 * vehicles, 64)
            self.velocity = linear(2 * vehicles, 64)
        self.hidden = linear(3 * 64, 128)
        self.out = linear(128, n_actions)  # Q(s, ·); with dueling, the advantage stream A(s, ·)
        if dueling:
            self.value = linear(128, 1)  # V(s)

    def forward(self, obs: torch.Tensor, noise_per_row: torch.Generator | None = None) -> torch.Tensor:
        """obs (B, V, 5) -> Q (B, 5). ``noise_per_row``: give each row its own fresh noise sample, drawn from this
        generator (``NoisyLinear.forward_per_row``), instead of the layers' shared ε buffers."""
        if obs.dim() != 3 or obs.shape[1:] != (self.vehicles, 5):
            raise ValueError(f"QNetwork expects obs of shape (B, {self.vehicles}, 5), got {tuple(obs.shape)}")
        if noise_per_row is not None and self.noisy:
            layer = lambda module, x: module.forward_per_row(x, noise_per_row)  # noqa: E731
        else:
            layer = lambda module, x: module(x)  # noqa: E731
        b = obs.shape[0]
        if self.flat:
            h = F.relu(layer(self.hidden, F.relu(layer(self.first, obs.reshape(b, -1)))))  # (B, 5V) -> 192 -> 128
        else:
            presence = F.relu(layer(self.presence, obs[:, :, 0]))                   # (B, V) -> (B, 64)
            position = F.relu(layer(self.position, obs[:, :, 1:3].reshape(b, -1)))  # (B, 2V) -> (B, 64)
            velocity = F.relu(layer(self.velocity, obs[:, :, 3:5].reshape(b, -1)))  # (B, 2V) -> (B, 64)
            h = F.relu(layer(self.hidden, torch.cat([presence, position, velocity], dim=1)))  # (B, 192) -> (B, 128)
        q = layer(self.out, h)                                                   # (B, 5)
        if self.dueling:
            # Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a')  (Wang et al., ICML 2016, Eq. 9)
            q = layer(self.value, h) + q - q.mean(dim=1, keepdim=True)           # (B, 1) + (B, 5)
        return q


def epsilon(config: TrainConfig, episode: int, step: int = 0) -> float:
    """MADQN's ε in episode 0, 1, ... (at env step `step` of the run): linear from eps_start to eps_end over
    eps_decay_episodes, then flat; or, with eps_decay_steps > 0, over that many env steps (SB3's schedule).

    Counted in episodes by default, not steps: early MADQN episodes end in a crash after ~15 steps, so a
    step-based schedule sized for 100-step episodes would leave ε near 1 for most of a 200-episode run."""
    if config.eps_decay_steps:
        frac = min(step / config.eps_decay_steps, 1.0)
    else:
        frac = min(episode / config.eps_decay_episodes, 1.0)
    return config.eps_start + frac * (config.eps_end - config.eps_start)


@torch.no_grad()
def act(q_net: QNetwork, obs: np.ndarray, config: TrainConfig, episode: int, rng: np.random.Generator,
        noise: torch.Generator, step: int = 0) -> np.ndarray:
    """Alg. 1 lines 6-7: one action per agent. obs (n_agents, V, 5) -> (n_agents,) int64."""
    x = torch.as_tensor(obs)
    if q_net.noisy and config.per_agent_noise == "batched":
        # ξ_i ~ ε: each agent acts on its own noise sample of the shared network, all agents in one pass
        return q_net(x, noise_per_row=noise).argmax(dim=1).numpy()
    if q_net.noisy and config.per_agent_noise == "shared":
        reset_noise(q_net, noise)  # one ξ ~ ε for the whole platoon (a deviation: Alg. 1 gives each agent its own)
        return q_net(x).argmax(dim=1).numpy()
    if q_net.noisy:
        actions = []
        for i in range(len(obs)):  # the same, agent by agent: resample the layers' ε, then one forward pass
            reset_noise(q_net, noise)
            actions.append(int(q_net(x[i : i + 1]).argmax()))
        return np.array(actions, dtype=np.int64)
    greedy = q_net(x).argmax(dim=1).numpy()
    explore = rng.random(len(obs)) < epsilon(config, episode, step)  # each agent draws its own ε-greedy choice
    return np.where(explore, rng.integers(0, len(ACTIONS), len(obs)), greedy).astype(np.int64)


def held_noise(noise: torch.Generator, step: int, hold: int, held: dict) -> torch.Generator:
    """The generator to act with at `step` (0, 1, ... within an episode) when each acting noise sample is held for
    `hold` steps: `noise` itself at the start of each period (its state is kept in `held`), then a replay of that
    state, which draws the same samples again."""
    if hold == 1:
        return noise
    if step % hold == 0:
        held["state"] = noise.get_state()
        return noise
    return torch.Generator().set_state(held["state"])


@torch.no_grad()
def q_diagnostics(q_net: QNetwork, obs: np.ndarray, generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What the agents' Q-values say at one step (issue 14; `train` logs them per episode). obs (A, V, 5) ->
        gap (A,):    max_a Q(s, a) - the second-highest Q(s, a) of the mean network (the action gap),
        spread (A,): mean over a of |Q(s, a, ξ_i) - Q(s, a)|, one fresh noise sample ξ_i per agent drawn from
                     `generator` (0 for plain layers): how far the noise moves the Q-values it acts on."""
    x = torch.as_tensor(obs)
    q_net.eval()
    mean = q_net(x)                                   # (A, 5): W = μ
    q_net.train()
    top2 = mean.topk(2, dim=1).values                 # (A, 2)
    if q_net.noisy:
        spread = (q_net(x, noise_per_row=generator) - mean).abs().mean(dim=1)
    else:
        spread = torch.zeros(len(x))
    return (top2[:, 0] - top2[:, 1]).numpy(), spread.numpy()


def td_target(target_net: QNetwork, reward: torch.Tensor, next_obs: torch.Tensor, terminated: torch.Tensor,
              gamma: float, online_net: QNetwork | None = None) -> torch.Tensor:
    """y = r at a terminal s', else r + γ max_a' Q(s', a', ε'; ζ⁻)  (Alg. 1 lines 14-18). -> (B,)
    With `online_net` (double DQN, a deviation: van Hasselt et al., AAAI 2016), the online network picks the
    action and the target network values it: r + γ Q(s', argmax_a' Q(s', a', ε; ζ), ε'; ζ⁻)."""
    with torch.no_grad():
        q_next = target_net(next_obs)                                                          # (B, 5)
        if online_net is None:
            best = q_next.max(dim=1).values                                                    # (B,)
        else:
            best = q_next.gather(1, online_net(next_obs).argmax(dim=1, keepdim=True)).squeeze(1)  # (B,)
        return reward + gamma * (1.0 - terminated) * best


def update_target(q_net: QNetwork, target_net: QNetwork) -> None:
    """ζ⁻ <- ζ: the target network becomes a copy of the online network (Alg. 1 lines 21-23)."""
    target_net.load_state_dict(q_net.state_dict())


def margin_loss(q_all: torch.Tensor, expert_action: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's large-margin loss (Hester et al. 2018, Eq. 2), per row: J_E = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E),
    l(a_E, a) = margin for a != a_E and 0 for a = a_E. q_all (B, 5), expert_action (B,) -> (B,), each >= 0; 0 when
    Q(s, a_E) leads every other action by at least the margin."""
    l = torch.full_like(q_all, margin).scatter(1, expert_action[:, None], 0.0)                # (B, 5)
    return (q_all + l).max(dim=1).values - q_all.gather(1, expert_action[:, None]).squeeze(1)  # (B,)


def learn(q_net: QNetwork, target_net: QNetwork, optimizer: torch.optim.Optimizer, batch, config: TrainConfig,
          noise: torch.Generator, is_demo: torch.Tensor | None = None) -> float:
    """One gradient step on (y - Q(s, a, ε; ζ))² (Eq. 8, Alg. 1 lines 10-20); returns the loss. With ``is_demo``
    (B,) bool, the rows that are demonstrations add DQfD's large-margin loss (`margin_loss`, weight 1)."""
    if q_net.noisy:
        reset_noise(q_net, noise)       # ξ ~ ε for the online network (line 11)
        reset_noise(target_net, noise)  # ξ' ~ ε for the target network (line 12), independently
    reward = batch.reward * config.reward_scale
    y = td_target(target_net, reward, batch.next_obs, batch.terminated, config.gamma,
                  q_net if config.double else None)                                             # (B,)
    q_all = q_net(batch.obs)                                                                    # (B, 5)
    q = q_all.gather(1, batch.action[:, None]).squeeze(1)                                      # (B,)
    loss = F.mse_loss(q, y)
    if config.loss == "huber":  # SB3's DQN loss, a deviation from Eq. 8
        loss = F.smooth_l1_loss(q, y)
    if is_demo is not None and bool(is_demo.any()):
        loss = loss + margin_loss(q_all[is_demo], batch.action[is_demo], config.demo_margin).mean()
    optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(q_net.parameters(), config.grad_clip)
    optimizer.step()
    return loss.detach().item()


def demonstrations(config: TrainConfig) -> ReplayBuffer:
    """DQfD's demonstration data: every agent's transitions of the scripted platoon (`scripted_actions`) on
    `demo_seeds(config)`, in a buffer that holds exactly them (never overwritten). The actions stored are the
    ones the env executed (``info["action"]``)."""
    env = make_env(config.density, **config.env_config)
    n_agents, vehicles = env.config["controlled_vehicles"], env.config["vehicles_count"]
    capacity = max(config.demo_episodes * env.config["duration"] * n_agents, 1)
    demos = ReplayBuffer(capacity, (vehicles, 5), seed=demo_seeds(config).start, n_actions=len(ACTIONS))
    for seed in demo_seeds(config):
        obs, info = env.reset(seed=seed)
        while True:
            next_obs, reward, terminated, truncated, info = env.step(scripted_actions(env))
            demos.push(obs, np.asarray(info["action"]), np.asarray(info["agents_rewards"], dtype=np.float32),
                       next_obs, np.full(n_agents, terminated))
            obs = next_obs
            if terminated or truncated:
                break
    if len(demos) < config.batch_size:
        raise ValueError(f"the {config.demo_episodes} demonstration episodes hold {len(demos)} transitions, fewer "
                         f"than batch_size {config.batch_size}; raise demo_episodes or lower batch_size")
    return demos


def mixed_batch(replay: ReplayBuffer, demos: ReplayBuffer, config: TrainConfig):
    """A minibatch of batch_size rows, the last round(demo_fraction * batch_size) of them demonstrations ->
    (Batch of tensors, is_demo (B,) bool)."""
    k = round(config.demo_fraction * config.batch_size)
    parts = [replay.sample(config.batch_size - k).as_tensors(), demos.sample(k).as_tensors()]
    batch = type(parts[0])(*(torch.cat(columns) for columns in zip(*parts)))
    return batch, torch.arange(config.batch_size) >= config.batch_size - k


def q_network(config: TrainConfig) -> QNetwork:
    """The Q-network of Fig. 3 for a run's settings (V from its env_config), freshly initialised."""
    return QNetwork(config.env_config.get("vehicles_count", 5), noisy=config.algo == "noisynet", sigma0=config.sigma0,
                    dueling=config.dueling, flat=config.network == "flat")


def untrained_network(config: TrainConfig) -> QNetwork:
    """The network ``train(config)`` starts from, before its first step: torch seeded with ``config.seed``, then
    ``q_network(config)``. torch's global generator is left as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        return q_network(config)


# ----- evaluation ---------------------------------------------------------------------------------------------
def greedy_policy(q_net: QNetwork):
    """The learned platoon without exploration: the mean network (NoisyNet) or ε = 0 (MADQN)."""

    @torch.no_grad()
    def policy(env, obs):
        q_net.eval()
        actions = q_net(torch.as_tensor(obs)).argmax(dim=1).numpy()
        q_net.train()
        return actions

    return policy


def random_policy(seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda env, obs: rng.integers(0, len(ACTIONS), len(obs))


def scripted_policy(env, obs):
    return scripted_actions(env)


def constant_policy(action: int | str):
    """A trivial platoon: every AV takes the same meta-action (an index or a name of ACTIONS) at every step."""
    index = ACTIONS.index(action) if isinstance(action, str) and action in ACTIONS else action
    if not (isinstance(index, (int, np.integer)) and 0 <= index < len(ACTIONS)):
        raise ValueError(f"unknown action {action!r}; valid: {', '.join(ACTIONS)} or 0-{len(ACTIONS) - 1}")
    return lambda env, obs: np.full(len(obs), int(index), dtype=np.int64)


def two_phase_policy(env, obs):
    """An open-loop plan of two phases (issue 14): every AV LANE_LEFT at the first step, FASTER at every later one."""
    return np.full(len(obs), ACTIONS.index("LANE_LEFT" if env.unwrapped.steps == 0 else "FASTER"), dtype=np.int64)


# The reference platoons every learner is read against: the scripted platoon, uniform random actions, each
# constant platoon (issue 13), and the two-phase plan (issue 14). A learner that does not beat the best constant
# one has not learned to drive.
REFERENCE_POLICIES = ("scripted", "random", *(f"constant:{a}" for a in ACTIONS), "two-phase")


def reference_policy(name: str):
    """"scripted", "random" (seed 0), "constant:<ACTION>" or "two-phase" -> the policy; anything else raises,
    naming the valid."""
    if name == "scripted":
        return scripted_policy
    if name == "random":
        return random_policy(0)
    if name == "two-phase":
        return two_phase_policy
    if name.startswith("constant:") and name.split(":", 1)[1] in ACTIONS:
        return constant_policy(name.split(":", 1)[1])
    raise ValueError(f"unknown reference policy {name!r}; valid: {', '.join(REFERENCE_POLICIES)}")


def play(policy, density: str, seeds, env_config: dict | None = None) -> list[dict]:
    """One greedy episode of ``policy(env, obs) -> actions`` per env seed -> one dict of its metrics per episode.
    env_config None: the default scene (DEFAULT_ENV_CONFIG); {}: make_env's own, the paper's."""
    env = make_env(density, **(DEFAULT_ENV_CONFIG if env_config is None else env_config))
    rows = []
    for seed in seeds:
        obs, info = env.reset(seed=int(seed))
        ret, steps = 0.0, 0
        while True:
            obs, reward, terminated, truncated, info = env.step(policy(env, obs))
            ret, steps = ret + reward, steps + 1
            if terminated or truncated:
                break
        rows.append({"seed": int(seed), "return": ret, "crashed": info["crashed"], "steps": steps,
                     "hdvs_to_pass": info["hdvs_to_pass"], "overtakes": info["overtakes"],
                     "own_lane_to_pass": info["own_lane_to_pass"], "own_lane_overtakes": info["own_lane_overtakes"],
                     "cohesion": info["cohesion"], "mean_speed": info["mean_speed"],
                     # the share of AV-steps with a time headway below t_h
                     "headway_violations": info["headway_violations"] / (steps * len(obs))})
    return rows


EVAL_METRICS = ("mean_return", "collision_rate", "overtake_rate", "mean_overtakes", "own_lane_overtake_rate",
                "mean_own_lane_overtakes", "cohesion", "mean_speed", "headway_violations")  # what `evaluate` reports


def summarise_episodes(rows: list[dict]) -> dict:
    """Per-episode metrics (``play``) -> their means over the episodes. Two rates: ``overtake_rate``, the share of
    episodes in which every HDV that started ahead of the rear AV ends behind every AV (in either lane; an
    episode with nothing to pass counts as done), and ``own_lane_overtake_rate``, the same over the HDVs that
    started in the platoon's lane, among the episodes that have one (nan if none has)."""
    mean = lambda key: float(np.mean([float(r[key]) for r in rows]))  # noqa: E731
    own = [r["own_lane_overtakes"] == r["own_lane_to_pass"] for r in rows if r["own_lane_to_pass"] > 0]
    return {"mean_return": mean("return"), "collision_rate": mean("crashed"),
            "overtake_rate": float(np.mean([r["overtakes"] == r["hdvs_to_pass"] for r in rows])),
            "mean_overtakes": mean("overtakes"),
            "own_lane_overtake_rate": float(np.mean(own)) if own else float("nan"),
            "mean_own_lane_overtakes": mean("own_lane_overtakes"),
            "cohesion": mean("cohesion"), "mean_speed": mean("mean_speed"),
            "headway_violations": mean("headway_violations"), "episodes": len(rows)}


def evaluate(policy, density: str, seeds, env_config: dict | None = None) -> dict:
    """Greedy episodes of ``policy(env, obs) -> actions`` on the given env seeds -> the summary metrics
    (``summarise_episodes`` of ``play``)."""
    return summarise_episodes(play(policy, density, seeds, env_config))


# ----- checkpoints and logs -----------------------------------------------------------------------------------
def episode_fields(n_agents: int) -> list[str]:
    """Columns of episodes.csv; r_av<i> is agent i's mean local reward per step; action_gap and q_noise are the
    median action gap and the mean noise spread of `q_diagnostics` over the episode's agent-steps (in the learner's
    reward_scale units)."""
    return ["episode", "return", *(f"r_av{i}" for i in range(n_agents)), "crashed", "overtakes", "mean_speed",
            "cohesion", "steps", "mean_loss", "exploration", "action_gap", "q_noise", "wall_s"]


EVAL_FIELDS = ["episode", "step", "mean_return", "collision_rate", "overtake_rate", "mean_overtakes", "cohesion",
               "mean_speed"]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read, or that belongs to another run."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Write atomically: a crash mid-write leaves the previous checkpoint intact."""
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, config: TrainConfig | None = None) -> dict:
    """Read a checkpoint; raise CheckpointError if it is missing, corrupt or (given config) from a different run."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no such file: {path}; give the checkpoint.pt of a training run's --out folder")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises many kinds for a damaged file
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint ({type(err).__name__}: {err}); "
                              "delete it (and its folder's CSVs) to start over") from err
    if not isinstance(state, dict) or "config" not in state or "q_net" not in state:
        raise CheckpointError(f"{path} is not a platoon training checkpoint")
    if config is not None:
        ours = {k: v for k, v in asdict(config).items() if k != "episodes"}
        theirs = {k: v for k, v in with_defaults(state["config"]).items() if k != "episodes"}
        diff = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
        if diff:
            detail = ", ".join(f"{k}: checkpoint {theirs.get(k)!r} vs now {ours.get(k)!r}" for k in diff)
            raise CheckpointError(f"checkpoint {path} belongs to a different run ({detail}); "
                                  "use another --out folder or the same settings")
    return state


def load_network(path: str | os.PathLike):
    """The trained Q-network of a network.pt or checkpoint.pt -> (QNetwork in train mode, TrainConfig)."""
    state = load_checkpoint(Path(path))
    config = TrainConfig.from_dict(state["config"])
    q_net = q_network(config)
    q_net.load_state_dict(state["q_net"])
    return q_net, config


def truncate_csv(path: Path, fields: list[str], episodes_done: int) -> None:
    """Keep the header and the rows of episodes <= episodes_done (rows logged after the last checkpoint go)."""
    rows = []
    if path.exists():
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["episode"]) <= episodes_done]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)


def append_row(path: Path, fields: list[str], row: dict) -> None:
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fields).writerow(row)
        f.flush()


# ----- the training loop (Alg. 1) ----------------------------------------------------------------------------
def train(config: TrainConfig | None = None, out_dir: str | os.PathLike | None = None, progress: bool = True) -> dict:
    """Run Alg. 1 for ``config.episodes`` episodes; resume from ``out_dir/checkpoint.pt`` if there is one.

    Returns {"config", "episodes" (list of row dicts), "evals" (list of row dicts), "q_net", "out_dir",
    "seconds" (wall time of this call in env.step, act, learn and evaluation)}.
    With ``out_dir`` None nothing is written (no checkpoint, no CSV).
    """
    from tqdm import tqdm  # the progress bar (plain text, also in notebooks)

    config = config or TrainConfig()
    torch.set_num_threads(config.torch_threads)
    out = Path(out_dir) if out_dir is not None else None
    torch.manual_seed(config.seed)
    noisy = config.algo == "noisynet"
    env = make_env(config.density, **config.env_config)
    n_agents = env.config["controlled_vehicles"]
    vehicles = env.config["vehicles_count"]
    q_net = q_network(config)  # what `untrained_network(config)` gives
    target_net = q_network(config)
    update_target(q_net, target_net)
    if config.optimizer == "adam":  # fused: one kernel for all parameters, 2-3x faster on this CPU
        optimizer = torch.optim.Adam(q_net.parameters(), lr=config.lr, fused=True)
    else:
        optimizer = torch.optim.RMSprop(q_net.parameters(), lr=config.lr, foreach=True)
    replay = ReplayBuffer(config.buffer_capacity, (vehicles, 5), seed=config.seed, n_actions=len(ACTIONS))
    rng = np.random.default_rng(config.seed)        # ε-greedy draws
    noise = torch.Generator().manual_seed(config.seed)  # every noise sample ξ
    probe = torch.Generator().manual_seed(TRAIN_SEED_BASE + config.seed)  # q_diagnostics' samples: ξ stays as it was
    counters = {"episode": 0, "step": 0, "gradient_steps": 0}
    episodes_log, evals_log = [], []
    ckpt = out / "checkpoint.pt" if out else None
    resuming = bool(ckpt and ckpt.exists())
    demos = demonstrations(config) if config.demo_episodes and not resuming else None  # DQfD option

    fields = episode_fields(n_agents)
    if out:
        if ckpt.exists():  # resume; a checkpoint of other settings is refused before anything is written
            state = load_checkpoint(ckpt, config)
            q_net.load_state_dict(state["q_net"])
            target_net.load_state_dict(state["target_net"])
            optimizer.load_state_dict(state["optimizer"])
            replay.load_state_dict(state["replay"])
            rng.bit_generator.state = state["rng"]
            noise.set_state(state["noise"])
            if "probe" in state:  # checkpoints before issue 14 have none: the diagnostics' stream starts afresh
                probe.set_state(state["probe"])
            if config.demo_episodes:
                demos = ReplayBuffer(state["demos"]["capacity"], (vehicles, 5), n_actions=len(ACTIONS))
                demos.load_state_dict(state["demos"])
            torch.set_rng_state(state["torch_rng"])
            counters = state["counters"]
            episodes_log, evals_log = state["episodes_log"], state["evals_log"]
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(asdict(config), indent=2))
        truncate_csv(out / "episodes.csv", fields, counters["episode"])
        truncate_csv(out / "evals.csv", EVAL_FIELDS, counters["episode"])

    def checkpoint():
        if ckpt:
            save_checkpoint(ckpt, {
                "config": asdict(config), "counters": dict(counters), "q_net": q_net.state_dict(),
                "target_net": target_net.state_dict(), "optimizer": optimizer.state_dict(),
                "replay": replay.state_dict(), "rng": rng.bit_generator.state, "noise": noise.get_state(),
                "probe": probe.get_state(), **({"demos": demos.state_dict()} if demos is not None else {}),
                "torch_rng": torch.get_rng_state(), "episodes_log": episodes_log, "evals_log": evals_log,
            })

    seeds = training_seeds(config)
    seconds = dict.fromkeys(("env", "act", "learn", "evaluate"), 0.0)
    if demos is not None and not resuming:  # DQfD's pre-training: demonstrations only, ζ⁻ copied every N⁻ steps
        for k in tqdm(range(config.demo_pretrain_steps), disable=not progress, desc="pre-training", unit="step",
                      file=sys.stderr):
            batch = demos.sample(config.batch_size).as_tensors()
            learn(q_net, target_net, optimizer, batch, config, noise, torch.ones(config.batch_size, dtype=torch.bool))
            if (k + 1) % config.target_period == 0:
                update_target(q_net, target_net)
        update_target(q_net, target_net)
    clock = time.perf_counter
    wall0 = time.perf_counter() - (episodes_log[-1]["wall_s"] if episodes_log else 0.0)
    bar = tqdm(total=config.episodes, initial=counters["episode"], disable=not progress, desc=config.algo,
               unit="ep", file=sys.stderr)
    while counters["episode"] < config.episodes:
        obs, info = env.reset(seed=seeds[counters["episode"]])
        ret, local, losses, steps, gaps, spreads, held = 0.0, np.zeros(n_agents), [], 0, [], [], {}
        while True:
            gap, spread = q_diagnostics(q_net, obs, probe)  # outside the timed parts
            gaps.append(gap)
            spreads.append(spread)
            t0 = clock()
            acting_noise = held_noise(noise, steps, config.noise_hold, held)
            action = act(q_net, obs, config, counters["episode"], rng, acting_noise, counters["step"])
            t1 = clock()
            next_obs, reward, terminated, truncated, info = env.step(action)
            t2 = clock()
            seconds["act"] += t1 - t0
            seconds["env"] += t2 - t1
            # line 9: the n agents' transitions (the actions the env executed); a crash ends the episode for all,
            # truncation is not terminal
            replay.push(obs, np.asarray(info["action"]), np.asarray(info["agents_rewards"], dtype=np.float32),
                        next_obs, np.full(n_agents, terminated))
            obs = next_obs
            counters["step"] += 1
            steps += 1
            ret += reward
            local += info["agents_rewards"]
            if counters["step"] > config.warmup_steps and len(replay) >= config.batch_size:
                if demos is None:
                    batch, is_demo = replay.sample(config.batch_size).as_tensors(), None
                else:
                    batch, is_demo = mixed_batch(replay, demos, config)
                losses.append(learn(q_net, target_net, optimizer, batch, config, noise, is_demo))
                counters["gradient_steps"] += 1
                seconds["learn"] += clock() - t2
            if counters["step"] % config.target_period == 0:  # lines 21-23: ζ⁻ <- ζ every N⁻ steps
                update_target(q_net, target_net)
            if terminated or truncated:
                break
        counters["episode"] += 1
        row = {"episode": counters["episode"], "return": ret,
               **{f"r_av{i}": local[i] / steps for i in range(n_agents)},
               "crashed": int(info["crashed"]), "overtakes": info["overtakes"], "mean_speed": info["mean_speed"],
               "cohesion": info["cohesion"], "steps": steps,
               "mean_loss": float(np.mean(losses)) if losses else math.nan,
               "exploration": mean_abs_sigma(q_net) if noisy else epsilon(config, counters["episode"] - 1,
                                                                           counters["step"]),
               "action_gap": float(np.median(gaps)), "q_noise": float(np.mean(spreads)),
               "wall_s": round(time.perf_counter() - wall0, 3)}
        episodes_log.append(row)
        if out:
            append_row(out / "episodes.csv", fields, row)
        if config.eval_every and counters["episode"] % config.eval_every == 0:
            t0 = clock()
            metrics = evaluate(greedy_policy(q_net), config.density, config.eval_seeds, config.env_config)
            seconds["evaluate"] += clock() - t0
            eval_row = {"episode": counters["episode"], "step": counters["step"],
                        **{k: metrics[k] for k in EVAL_FIELDS[2:]}}
            evals_log.append(eval_row)
            if out:
                append_row(out / "evals.csv", EVAL_FIELDS, eval_row)
        if counters["episode"] % config.checkpoint_every == 0 or counters["episode"] == config.episodes:
            checkpoint()
        bar.update(1)
        bar.set_postfix(ret=f"{ret:.0f}", crashes=sum(r["crashed"] for r in episodes_log))
    bar.close()
    return {"config": config, "episodes": episodes_log, "evals": evals_log, "q_net": q_net, "out_dir": out,
            "seconds": seconds}
