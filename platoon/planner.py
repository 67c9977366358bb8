"""The ceiling: a planner that looks ahead in the simulator (a reference of steps 6-7, not a learner).

At each decision the planner tries actions on deep copies of the env and keeps the joint action with the best
return over a horizon. A deployed platoon cannot do this: the planner reads the simulator's future, the HDVs'
driver models included, so it is not a learner to beat but the upper reference that says how much of the headroom
above the trivial platoons a learner takes.

The joint action space of 4 AVs has 5^4 = 625 actions; the planner searches it in the AVs' order instead (the
priority order of [chen2021]'s safety supervisor): it starts from the base policy's joint action (the scripted
platoon's), then for the leader, then each follower in turn, it tries the AV's other 4 actions with the AVs before
it on the actions already chosen and the AVs after it on the base policy's, and keeps an action only if it
raises the return. A candidate's return is the sum of the env's rewards over `horizon` decisions on a copy of the
env: the candidate joint action first, the base policy after it, until the horizon or the episode's end. That is
1 + 4 x 4 = 17 rollouts of at most `horizon` decisions per decision. The copies start from the env's own random
state, so the planner is deterministic for a given scene, and the env it plans for is never advanced.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from platoon.env import ACTIONS, PlatoonOvertakingEnv
from platoon.scripted import scripted_policy


@dataclass(frozen=True)
class PlannerBudget:
    """How far and how the planner looks ahead."""

    horizon: int = 10
    """decisions simulated per candidate joint action (the candidate first, then the base policy)"""

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or not 1 <= self.horizon <= 100:
            raise ValueError(f"horizon must be a whole number of decisions in [1, 100], got {self.horizon!r}")


def rollout_return(env: PlatoonOvertakingEnv, first: np.ndarray, horizon: int, base=scripted_policy) -> float:
    """The return of joint action `first` (n_agents,), then the base policy, over `horizon` decisions of a deep copy
    of `env` (sum of the env's rewards; a crash or the time limit ends it early)."""
    sim, action, total = copy.deepcopy(env), first, 0.0
    for _ in range(horizon):
        _, reward, terminated, truncated, _ = sim.step(action)
        total += reward
        if terminated or truncated:
            break
        action = base(sim, None)
    return total


def plan(env: PlatoonOvertakingEnv, budget: PlannerBudget = PlannerBudget(), base=scripted_policy) -> np.ndarray:
    """The planner's joint action (n_agents,) int64 for the env's current state, searched in the AVs' order."""
    chosen = np.array(base(env, None), dtype=np.int64)
    best = rollout_return(env, chosen, budget.horizon, base)
    for k in range(len(chosen)):  # the leader first
        for a in [a for a in range(len(ACTIONS)) if a != chosen[k]]:
            trial = chosen.copy()
            trial[k] = a
            value = rollout_return(env, trial, budget.horizon, base)
            if value > best + 1e-9:  # strictly better: a tie keeps the base policy's action
                chosen, best = trial, value
    return chosen


def planner_policy(budget: PlannerBudget = PlannerBudget()):
    """The planner as a policy ``policy(env, obs) -> actions`` (it reads the env, not the observation)."""
    return lambda env, obs: plan(env, budget)
