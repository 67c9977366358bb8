"""The look-ahead planner (platoon.planner) on hand-built scenes where the right action is known, its determinism,
and that planning never advances the env it plans for."""
import numpy as np
import pytest

from platoon.env import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, make_env
from platoon.planner import PlannerBudget, base_policy, candidates, plan, planner_policy, rollout_return
from platoon.scripted import hand_scene

PLATOON = [(250.0, 1, 25.0), (205.0, 1, 25.0), (160.0, 1, 25.0), (115.0, 1, 25.0)]  # lane 1, 45 m apart, 25 m/s
SLOW_AHEAD = [(290.0, 1, 15.0)]  # 40 m ahead of the leader in its lane, 10 m/s slower; lane 0 free
ALONGSIDE = [(250.0, 0, 25.0)]  # beside the leader in the other lane, at its speed
BUDGET = PlannerBudget(horizon=6)


def scene(hdvs, **config):
    """The paper's scene (no safety layer: the planner alone must keep the platoon safe) with placed vehicles."""
    env = hand_scene(make_env("low", **config), PLATOON, hdvs)
    env.mark_start()
    return env


@pytest.mark.parametrize("bases", [("scripted", "FASTER"), ("IDLE",)])
def test_the_leader_changes_lane_behind_a_slow_hdv_with_the_other_lane_free(bases):
    """Whatever the base policy (the scripted platoon changes lane here itself; IDLE would run into the HDV), the
    planner's leader moves to the free lane."""
    env = scene(SLOW_AHEAD)
    assert plan(env, PlannerBudget(horizon=6, bases=bases))[0] == LANE_LEFT


def test_the_leader_does_not_change_into_an_hdv_alongside():
    """By hand: LANE_LEFT puts the leader into the HDV beside it (a crash: r_c = -1 at weight 200, averaged into the
    platoon's reward); the planner's leader keeps its lane, and the rollout of that lane change is indeed far worse
    than keeping the lane."""
    env = scene(ALONGSIDE)
    actions = plan(env, BUDGET)
    assert actions[0] != LANE_LEFT
    keep, change = (np.full(4, IDLE), np.array([LANE_LEFT, IDLE, IDLE, IDLE]))
    assert rollout_return(env, change, BUDGET.horizon) < rollout_return(env, keep, BUDGET.horizon) - 50


def test_two_runs_on_one_scene_give_the_same_actions_and_the_env_is_not_advanced():
    env = make_env("middle")
    env.reset(seed=301)
    before = [(v.position.copy(), v.speed) for v in env.road.vehicles]
    state = env.np_random.bit_generator.state
    first = plan(env, BUDGET)
    assert np.array_equal(first, plan(env, BUDGET))
    assert [(tuple(p), s) for p, s in before] == [(tuple(v.position), v.speed) for v in env.road.vehicles]
    assert env.np_random.bit_generator.state == state and env.steps == 0
    played = []  # the first decisions of two episodes from the same seed, each planned afresh
    for _ in range(2):
        env.reset(seed=301)
        actions = []
        for _ in range(3):
            actions.append(tuple(plan(env, BUDGET)))
            if env.step(np.array(actions[-1]))[2]:
                break
        played.append(actions)
    assert played[0] == played[1]
    assert np.array_equal(planner_policy(BUDGET)(env, None), plan(env, BUDGET))


@pytest.mark.parametrize("field, value", [("horizon", 0), ("horizon", 101), ("horizon", 2.5), ("horizon", True),
                                          ("avs", 0), ("avs", 9)])
def test_a_bad_budget_is_one_line(field, value):
    with pytest.raises(ValueError, match=f"{field} must be a whole number in"):
        PlannerBudget(**{field: value})


@pytest.mark.parametrize("bases", [(), ("scripted", "scripted"), ("NITRO",), "scripted"])
def test_bad_bases_name_the_valid_ones(bases):
    with pytest.raises(ValueError, match="bases must be distinct names among scripted, LANE_LEFT"):
        PlannerBudget(bases=bases)


def test_a_budget_from_json_is_the_same_budget():
    """A cache key holds the budget as JSON, where the bases are a list: read back, it is the same budget."""
    assert PlannerBudget(bases=["scripted", "FASTER"]) == PlannerBudget()
    assert PlannerBudget().doubled() == PlannerBudget(horizon=2 * PlannerBudget().horizon)


def test_with_several_bases_a_candidate_is_valued_by_the_best_of_them():
    """By hand, on a real scene: the planner's start is the base joint action with the best rollout, and no
    candidate it keeps is worth less than that start under the best base."""
    env = make_env("high")
    env.reset(seed=200)
    budget = PlannerBudget(horizon=4)
    starts = [base_policy(b)(env, None) for b in budget.bases]
    best = max(max(rollout_return(env, s, 4, base_policy(b)) for b in budget.bases) for s in starts)
    chosen = plan(env, budget)
    assert max(rollout_return(env, chosen, 4, base_policy(b)) for b in budget.bases) >= best - 1e-9


def test_a_lane_change_off_the_road_is_not_a_candidate():
    """The platoon starts in lane 1 of two (the right one): LANE_RIGHT drives exactly as IDLE there (the oracle:
    the same rollout, step by step), so it is skipped; LANE_LEFT is not."""
    env = scene(SLOW_AHEAD)
    assert env.controlled_vehicles[0].target_lane_index[2] == 1
    assert candidates(env, 0, FASTER) == [LANE_LEFT, IDLE, SLOWER]
    keep, right, left = (np.array([a, IDLE, IDLE, IDLE]) for a in (IDLE, LANE_RIGHT, LANE_LEFT))
    assert rollout_return(env, right, 3) == rollout_return(env, keep, 3) != rollout_return(env, left, 3)


def test_evaluate_plays_the_planner_as_a_reference_policy(capsys):
    """`python -m platoon evaluate --policy planner` gives what evaluate gives for planner_policy on that scene."""
    import json

    from platoon.__main__ import main
    from platoon.evaluation import evaluate
    from platoon.scenes import DEFAULT_ENV_CONFIG

    assert main(["evaluate", "--policy", "planner", "--seeds", "200", "--set", 'env_config={"duration": 2}',
                 "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    oracle = evaluate(planner_policy(), "low", [200], {**DEFAULT_ENV_CONFIG, "duration": 2})
    assert metrics["seeds"] == [200] and metrics["returns"] == oracle["returns"]


def test_bench_planner_prints_its_cost_per_decision(capsys):
    from platoon.__main__ import main

    assert main(["bench", "planner", "--density", "low", "--decisions", "1", "--horizon", "2"]) == 0
    out = capsys.readouterr().out
    assert "env steps and" in out and "per decision" in out and "a whole episode" in out
    assert "the scripted platoon's on the same seed" in out
    assert "a report's planner rows (300 episodes)" in out and "its 8 reference platoons (2400 episodes)" in out
    assert "the first 1 decisions with the chosen action's rollouts reused" in out and "planned afresh" in out


@pytest.mark.parametrize("density", ["low", "high"])
def test_the_policy_reuses_the_chosen_rollouts_and_plays_what_planning_afresh_plays(density, monkeypatch):
    """`planner_policy` keeps the chosen joint action's rollouts and continues them one decision on; planning
    afresh at every decision (an empty `kept` each time) is the oracle: every joint action's value, so the same
    actions and rewards, over a 10-decision episode of the default scene; with 2 bases, each base's rollout of its
    own start is the kept one continued, 2 rollouts fewer per decision after the first."""
    from platoon import planner
    from platoon.scenes import DEFAULT_ENV_CONFIG

    made = []
    simulate = planner.simulate
    monkeypatch.setattr(planner, "simulate", lambda *args: made.append(1) or simulate(*args))

    def play(reuse: bool) -> tuple[list, int]:  # (action, reward, every joint action's value) per decision; rollouts
        env = make_env(density, **{**DEFAULT_ENV_CONFIG, "duration": 10})
        env.reset(seed=201)
        made.clear()
        kept, steps = {}, []
        for _ in range(10):
            memo = kept if reuse else {}  # an empty one each decision: planned afresh
            action = plan(env, BUDGET, memo)
            _, reward, terminated, truncated, _ = env.step(action)
            steps.append((tuple(action), reward, dict(memo["values"])))
            if terminated or truncated:
                break
        return steps, len(made)

    (kept, kept_rollouts), (afresh, afresh_rollouts) = play(True), play(False)
    assert kept == afresh and len(kept) > 3  # the values bit for bit, so the same actions and rewards
    assert kept_rollouts == afresh_rollouts - 2 * (len(kept) - 1)  # each base's own start, after the first decision


def test_a_kept_rollout_is_not_reused_when_another_action_was_played():
    """The caller played IDLE, not the planner's choice: the env is not where the kept rollouts left their copies,
    so the next decision rolls everything out afresh and equals planning afresh."""
    from platoon import planner

    env = make_env("middle")
    env.reset(seed=301)
    kept = {}
    chosen = plan(env, BUDGET, kept)
    other = np.full(4, IDLE) if not np.array_equal(chosen, np.full(4, IDLE)) else np.full(4, SLOWER)
    env.step(other)
    assert kept["state"] != planner.fingerprint(env)
    fresh = {}
    assert np.array_equal(plan(env, BUDGET, kept), plan(env, BUDGET, fresh))
    assert kept["values"] == fresh["values"]
