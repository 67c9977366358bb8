"""The look-ahead planner (platoon.planner) on hand-built scenes where the right action is known, its determinism,
and that planning never advances the env it plans for."""
import numpy as np
import pytest

from platoon.env import IDLE, LANE_LEFT, make_env
from platoon.planner import PlannerBudget, plan, planner_policy, rollout_return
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


@pytest.mark.parametrize("base", ["scripted", "idle"])
def test_the_leader_changes_lane_behind_a_slow_hdv_with_the_other_lane_free(base):
    """Whatever the base policy (the scripted platoon changes lane here itself; IDLE would run into the HDV), the
    planner's leader moves to the free lane."""
    env = scene(SLOW_AHEAD)
    kwargs = {} if base == "scripted" else {"base": lambda env, obs: np.full(4, IDLE)}
    assert plan(env, BUDGET, **kwargs)[0] == LANE_LEFT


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


@pytest.mark.parametrize("horizon", [0, 101, 2.5, True])
def test_a_bad_horizon_is_one_line(horizon):
    with pytest.raises(ValueError, match="horizon must be a whole number of decisions in"):
        PlannerBudget(horizon=horizon)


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
