"""Step 5b: learning from demonstrations, DQfD (Hester et al., "Deep Q-learning from Demonstrations", AAAI 2018).

Beyond the paper (docs/deviations.md, deviation 30): the project's default learner is Alg. 1 plus three parts of
DQfD, all of them here.

1. A demonstration buffer D_E: every agent's transitions of the scripted platoon (`platoon.env.scripted_actions`)
   on `demo_episodes` episodes of their own env seeds (`platoon.evaluation.demo_seeds`), kept for the whole run
   and never overwritten (`demonstrations`).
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

import sys

import numpy as np
import torch
from tqdm import tqdm

from platoon.env import ACTIONS, make_env, rollout
from platoon.evaluation import demo_seeds
from platoon.scripted import scripted_policy
from platoon.replay import Batch, ReplayBuffer


def empty_buffer(config, env) -> ReplayBuffer:
    """D_E before it is filled: room for exactly `demo_episodes` full episodes of `env`'s agents."""
    n_agents, vehicles = env.config["controlled_vehicles"], env.config["vehicles_count"]
    capacity = max(config.demo_episodes * env.config["duration"] * n_agents, 1)
    seeds = demo_seeds(config.seed, config.demo_episodes)
    return ReplayBuffer(capacity, (vehicles, 5), seed=seeds.start, n_actions=len(ACTIONS))


def fill_demonstrations(demos: ReplayBuffer, config, env) -> ReplayBuffer:
    """Push every agent's transitions of the scripted platoon on `demo_seeds(config.seed, config.demo_episodes)`
    into `demos`. The actions stored are the ones the env executed (``info["action"]``)."""
    n_agents = env.config["controlled_vehicles"]
    for seed in demo_seeds(config.seed, config.demo_episodes):
        for s in rollout(env, scripted_policy, seed):
            demos.push(s.obs, np.asarray(s.info["action"]), np.asarray(s.info["agents_rewards"], dtype=np.float32),
                       s.next_obs, np.full(n_agents, s.terminated))
    if len(demos) < config.batch_size:
        raise ValueError(f"the {config.demo_episodes} demonstration episodes hold {len(demos)} transitions, fewer "
                         f"than batch_size {config.batch_size}; raise demo_episodes or lower batch_size")
    return demos


def demonstrations(config) -> ReplayBuffer:
    """D_E of a run's settings, filled: `fill_demonstrations` on a fresh env of the run's scene."""
    env = make_env(config.density, **config.env_config)
    return fill_demonstrations(empty_buffer(config, env), config, env)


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
