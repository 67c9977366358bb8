"""The ceiling: a planner that looks ahead in the simulator (a reference of steps 6-7, not a learner).

At each decision the planner tries actions on deep copies of the env and keeps the joint action with the best
return over a horizon. A deployed platoon cannot do this: the planner reads the simulator's future, the HDVs'
driver models included, so it is not a learner to beat but the upper reference that says how much of the headroom
above the trivial platoons a learner takes.

A candidate's value is what the best of several base policies makes of it: the sum of the env's rewards over
`horizon` decisions on a deep copy of the env, the candidate joint action first, then a base policy, until the
horizon or the episode's end; the best over the bases. With the scripted platoon and every AV on FASTER as bases,
the planner does at least as well as either over its horizon (rollout with several base policies, [bertsekas2019]).

The joint action space of 4 AVs has 5^4 = 625 actions; the planner searches it in the AVs' order instead (the
priority order of [chen2021]'s safety supervisor): it starts from the best of the bases' own joint actions, then
for the leader and each of the next `avs - 1` followers in turn, it tries the AV's other actions with the AVs
before it on the actions already chosen and the AVs after it on the start's, and keeps an action only if it raises
the value. A lane change toward a lane the road does not have is skipped (it drives exactly as IDLE), and a joint
action is valued once. That is at most (2 + 3 `avs`) x 2 rollouts of `horizon` decisions per decision on a
two-lane road with two bases. The copies start from the env's own random state and the HDVs' driver models are
deterministic, so a rollout predicts the env exactly, the planner is deterministic for a given scene, and the env
it plans for is never advanced.

Why these defaults (a pilot of one episode per choice, an anecdote; the budget check in `platoon.ceiling` tests the
horizon on the screen's scenes): with the scripted platoon as the only base, a horizon of 10 scored below its own
base at low density (a short look-ahead trades the passes that pay later for speed now) and longer horizons only
matched it, while at high density, where the scripted platoon is weak, it stayed below every AV on FASTER; with
both bases it beat both at both densities. Searching all 4 AVs instead of the leader alone cost 3.4 times as
much for a difference of about 1% of the return. The horizon was 10 until the budget check's first scenes at high
density moved far more than 2% at twice that horizon; it is 20 since (`results/ceiling.json` keeps both).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from platoon.env import ACTIONS, LANE_LEFT, LANE_RIGHT, PlatoonOvertakingEnv
from platoon.scripted import scripted_policy

BASES = ("scripted", *ACTIONS)  # a base policy: the scripted platoon, or every AV on one action


def base_policy(name: str):
    """A base policy by name (BASES) -> ``policy(env, obs) -> actions``."""
    if name == "scripted":
        return scripted_policy
    action = ACTIONS.index(name)
    return lambda env, obs: np.full(len(env.controlled_vehicles), action, dtype=np.int64)


@dataclass(frozen=True)
class PlannerBudget:
    """How far and how the planner looks ahead."""

    horizon: int = 20
    """decisions simulated per candidate joint action (the candidate first, then a base policy)"""
    avs: int = 1
    """AVs that search their action, the leader first (the others keep the start's)"""
    bases: tuple[str, ...] = ("scripted", "FASTER")
    """the base policies a candidate is rolled out with (BASES names); its value is the best of theirs"""

    def __post_init__(self):
        for name, high in (("horizon", 100), ("avs", 8)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= high:
                raise ValueError(f"{name} must be a whole number in [1, {high}], got {value!r}")
        bases = tuple(self.bases) if isinstance(self.bases, (list, tuple)) else ()
        if not bases or any(b not in BASES for b in bases) or len(set(bases)) < len(bases):
            raise ValueError(f"bases must be distinct names among {', '.join(BASES)}, got {self.bases!r}")
        object.__setattr__(self, "bases", bases)  # a JSON list (a cache's key) becomes the tuple again

    def doubled(self) -> PlannerBudget:
        """The budget with twice the horizon: the check that the chosen one is long enough."""
        return PlannerBudget(horizon=2 * self.horizon, avs=self.avs, bases=self.bases)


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


def plan(env: PlatoonOvertakingEnv, budget: PlannerBudget = PlannerBudget()) -> np.ndarray:
    """The planner's joint action (n_agents,) int64 for the env's current state, searched in the AVs' order."""
    bases, values = [base_policy(b) for b in budget.bases], {}

    def value(joint: np.ndarray) -> float:  # the best base's rollout return, each joint action rolled out once
        key = tuple(int(a) for a in joint)
        if key not in values:
            values[key] = max(rollout_return(env, joint, budget.horizon, base) for base in bases)
        return values[key]

    starts = [np.array(base(env, None), dtype=np.int64) for base in bases]
    chosen = max(starts, key=value)  # the first of the best: ties go to the earlier base
    for k in range(min(budget.avs, len(chosen))):  # the leader first
        for a in candidates(env, k, chosen[k]):
            trial = chosen.copy()
            trial[k] = a
            if value(trial) > value(chosen) + 1e-9:  # strictly better: a tie keeps the action it has
                chosen = trial
    return chosen


def candidates(env: PlatoonOvertakingEnv, k: int, current: int) -> list[int]:
    """AV k's actions other than `current`, without a lane change toward a lane the road lacks (it drives as IDLE)."""
    lane = env.controlled_vehicles[k].target_lane_index[2]
    missing = {LANE_LEFT} if lane == 0 else set()
    missing |= {LANE_RIGHT} if lane == env.config["lanes_count"] - 1 else set()
    return [a for a in range(len(ACTIONS)) if a != current and a not in missing]


def planner_policy(budget: PlannerBudget = PlannerBudget()):
    """The planner as a policy ``policy(env, obs) -> actions`` (it reads the env, not the observation)."""
    return lambda env, obs: plan(env, budget)
