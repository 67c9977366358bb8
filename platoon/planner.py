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

Because a rollout predicts the env exactly, the chosen joint action's rollouts say what the next decision's would
be: once that action is played, the rollout of a base continued by one decision is that base's rollout of its own
start from the new state. `planner_policy` keeps them and reuses them when the env is where their first step left
their copies (`fingerprint`: the time, every vehicle's kinematics, lanes and set speed, the RNG), so a decision
rolls out 2 of its up to 10 fewer, with the same values bit for bit (tested against planning afresh).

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
from typing import NamedTuple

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


class Rollout(NamedTuple):
    """One rollout on a deep copy of the env: per decision its joint action, reward and the state after it
    (`fingerprint`); the copy after the last step and the base policy's next action (None: the episode ended)."""

    actions: list[tuple[int, ...]]
    rewards: list[float]
    states: list[tuple]
    sim: PlatoonOvertakingEnv
    next_action: np.ndarray | None


def simulate(env: PlatoonOvertakingEnv, first: np.ndarray, horizon: int, base=scripted_policy) -> Rollout:
    """Joint action `first` (n_agents,), then the base policy, for `horizon` decisions of a deep copy of `env` (a
    crash or the time limit ends it early)."""
    return extend(Rollout([], [], [], copy.deepcopy(env), first), horizon, base)


def extend(rollout: Rollout, decisions: int, base) -> Rollout:
    """The rollout `decisions` decisions further on its copy (fewer if the episode ends)."""
    actions, rewards, states, sim, action = rollout
    for _ in range(decisions):
        if action is None:
            break
        _, reward, terminated, truncated, _ = sim.step(action)
        actions.append(tuple(int(a) for a in action))
        rewards.append(reward)
        states.append(fingerprint(sim))
        action = None if terminated or truncated else base(sim, None)
    return Rollout(actions, rewards, states, sim, action)


def one_decision_on(rollout: Rollout, base) -> Rollout:
    """The same base's rollout from the state after the first decision, over the same horizon: the rollout's
    decisions from the second on and one more. Its first action is the one the base took there, and the copies
    and the HDVs' driver models are deterministic, so it is what `simulate` from that state would play."""
    later = Rollout(rollout.actions[1:], rollout.rewards[1:], rollout.states[1:], rollout.sim, rollout.next_action)
    return extend(later, 1, base)


def fingerprint(env: PlatoonOvertakingEnv) -> tuple:
    """The state a decision sees: the time, every vehicle's kinematics, lanes, set speed and crash, the RNG."""
    return (env.time, env.steps, str(env.np_random.bit_generator.state),
            tuple((*v.position.tolist(), v.heading, v.speed, v.lane_index, getattr(v, "target_lane_index", None),
                   getattr(v, "target_speed", None), v.crashed) for v in env.road.vehicles))


def rollout_return(env: PlatoonOvertakingEnv, first: np.ndarray, horizon: int, base=scripted_policy) -> float:
    """The return of joint action `first` (n_agents,), then the base policy, over `horizon` decisions of a deep copy
    of `env` (sum of the env's rewards; a crash or the time limit ends it early)."""
    return sum(simulate(env, first, horizon, base).rewards)


def plan(env: PlatoonOvertakingEnv, budget: PlannerBudget = PlannerBudget(), kept: dict | None = None
         ) -> np.ndarray:
    """The planner's joint action (n_agents,) int64 for the env's current state, searched in the AVs' order.
    `kept` (a dict the caller keeps between decisions, `planner_policy`'s): the rollouts of the last decision's
    chosen joint action, reused one decision on when the env is where their first step left their copies; it also
    receives this decision's values, {joint action: value}."""
    bases, values, rollouts = {b: base_policy(b) for b in budget.bases}, {}, {}
    if kept and kept["state"] == fingerprint(env):  # the chosen action was played: its rollouts go on from here
        for name, rollout in kept["rollouts"].items():
            if len(rollout.actions) > 1:  # its second decision is this one's first
                rollouts[(rollout.actions[1], name)] = one_decision_on(rollout, bases[name])

    def value(joint: np.ndarray) -> float:  # the best base's rollout return, each joint action rolled out once
        key = tuple(int(a) for a in joint)
        if key not in values:
            for name, base in bases.items():
                if (key, name) not in rollouts:
                    rollouts[(key, name)] = simulate(env, joint, budget.horizon, base)
            values[key] = max(sum(rollouts[(key, name)].rewards) for name in bases)
        return values[key]

    starts = [np.array(base(env, None), dtype=np.int64) for base in bases.values()]
    chosen = max(starts, key=value)  # the first of the best: ties go to the earlier base
    for k in range(min(budget.avs, len(chosen))):  # the leader first
        for a in candidates(env, k, chosen[k]):
            trial = chosen.copy()
            trial[k] = a
            if value(trial) > value(chosen) + 1e-9:  # strictly better: a tie keeps the action it has
                chosen = trial
    if kept is not None:
        key = tuple(int(a) for a in chosen)
        kept["rollouts"] = {name: rollouts[(key, name)] for name in bases}
        kept["state"] = rollouts[(key, next(iter(bases)))].states[0]  # where playing `chosen` leaves the env
        kept["values"] = values  # {joint action: its value}, every one this decision tried
    return chosen


def candidates(env: PlatoonOvertakingEnv, k: int, current: int) -> list[int]:
    """AV k's actions other than `current`, without a lane change toward a lane the road lacks (it drives as IDLE)."""
    lane = env.controlled_vehicles[k].target_lane_index[2]
    missing = {LANE_LEFT} if lane == 0 else set()
    missing |= {LANE_RIGHT} if lane == env.config["lanes_count"] - 1 else set()
    return [a for a in range(len(ACTIONS)) if a != current and a not in missing]


def planner_policy(budget: PlannerBudget = PlannerBudget()):
    """The planner as a policy ``policy(env, obs) -> actions`` (it reads the env, not the observation), keeping the
    chosen action's rollouts for the next decision (`plan`'s `kept`)."""
    kept = {}
    return lambda env, obs: plan(env, budget, kept)
