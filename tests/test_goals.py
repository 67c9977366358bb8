"""The confirmation's goals (`platoon.goals`), by hand."""
import numpy as np
import pytest

from platoon import goals


def ev(returns, collision_rate=0.0, **extra):
    return {"mean_return": float(np.mean(returns)), "returns": returns, "seeds": [200, 201],
            "collision_rate": collision_rate, **extra}


# three training seeds on scenes 200-201, layers on; their unshielded twins collide in 0.5, 0.0 and 0.1
EVALS = [ev([50.0, 60.0], unshielded=ev([0.0, 10.0], 0.5)), ev([45.0, 45.0], unshielded=ev([5.0, 5.0], 0.0)),
         ev([60.0, 70.0], unshielded=ev([20.0, 10.0], 0.1))]
POLICIES = {"scripted": ev([40.0, 50.0]), "constant:FASTER": ev([30.0, 35.0]), "constant:IDLE": ev([10.0, 10.0])}
TEST = {"learned": False, "vs_constant": (5.0, 1.0, 9.0), "vs_start": (3.0, -2.5, 8.5), "start": "pre-trained"}
PLANNER = {"seeds": [201], "mean_return": 80.0, "collision_rate": 0.0}  # layers on, scene 201 only
PLANNER_OFF = {"seeds": [201], "mean_return": 20.0, "collision_rate": 0.5}


def test_each_goal_by_hand_and_how_far_it_is_missed():
    """Collision rate unshielded (0.5 + 0 + 0.1) / 3 = 0.20 > 0.10: short by 0.10 (the layers-on rate, 0, would
    meet it). Learner - teacher per seed 55-45, 45-45, 65-45 = 10, 0, 20: mean 10, s = 10, half-width
    t_{2, 0.975} 10 / sqrt(3) = 4.303 x 5.774 = 24.84: met (mean >= 0) though its interval reaches below 0. Not
    learned: the lowest interval end not above 0 is -2.5. The planner on scene 201: 80 - 35 = +45 over the best
    constant (FASTER), 80 - 50 = +30 over the teacher, collision rate unshielded 0.5 (0 with the layers)."""
    row = goals.goal_row(EVALS, POLICIES, TEST, "low", PLANNER, PLANNER_OFF)
    assert row["collision"] == pytest.approx(0.2) and row["met"] == {"collision": False, "learned": False,
                                                                     "teacher": True}
    assert row["teacher"] == pytest.approx((10.0, 10.0 - 24.84, 10.0 + 24.84), abs=0.01)
    assert row["shortfall"] == -2.5
    assert row["planner"] == pytest.approx({"scenes": 1, "collision": 0.5, "over_constant": 45.0,
                                            "over_teacher": 30.0})
    assert goals.could(row) == "collision: no (0.50); learned: yes (+45.0 over the best constant); on 1 scene"
    line = goals.format_goals({("low", "noisynet"): row}, {"noisynet": "NoisyNet-MADQN"}).splitlines()[2]
    assert line == ("| low / NoisyNet-MADQN | 3 | 0.20: short by 0.10 | no: an interval reaches -2.5 | "
                    "+10.0 [-14.8, +34.8]: met | 1 of 3 | collision: no (0.50); learned: yes (+45.0 over the best "
                    "constant); on 1 scene |")


def test_the_teacher_is_a_goal_only_where_the_goals_say_and_a_bare_scene_is_its_own_unshielded_twin():
    """At middle density the teacher sets no goal (2 goals, not 3); a scene without layers (the paper's: no
    unshielded twin) is judged on its own collision rate, and so is the planner's (no unshielded summary)."""
    bare = [{k: v for k, v in e.items() if k != "unshielded"} for e in EVALS]
    learned = {**TEST, "learned": True, "vs_start": (3.0, 0.5, 5.5)}
    row = goals.goal_row(bare, POLICIES, learned, "middle", PLANNER, None)
    assert row["met"] == {"collision": True, "learned": True, "teacher": None} and row["shortfall"] is None
    assert row["planner"]["collision"] == 0.0 and goals.could(row) == "every goal met"
    assert goals.format_goals({("middle", "madqn"): row}, {"madqn": "MADQN"}).splitlines()[2] == (
        "| middle / MADQN | 3 | 0.00: met | yes (3 seeds: an anecdote, a claim needs 5) | +10.0 [-14.8, +34.8] "
        "(no goal here) | 2 of 2 | every goal met |")
    worse = goals.goal_row(bare, {**POLICIES, "scripted": ev([60.0, 70.0])}, learned, "low", None, None)
    assert worse["met"]["teacher"] is False and goals.could(worse) == "the planner has not played these scenes"
    assert "-10.0 [-34.8, +14.8]: short by 10.0 |" in goals.format_goals({("low", "madqn"): worse}, {"madqn": "MADQN"})


def test_one_seed_is_no_interval_not_a_shortfall():
    """With one training seed the learned test has no interval (its ends are nan): the goal is not met, and the
    table says why instead of printing "reaches +nan"."""
    nan = float("nan")
    one = {**TEST, "vs_constant": (5.0, nan, nan), "vs_start": (3.0, nan, nan)}
    row = goals.goal_row(EVALS[:1], POLICIES, one, "low", None, None)
    line = goals.format_goals({("low", "noisynet"): row}, {"noisynet": "NoisyNet-MADQN"}).splitlines()[2]
    assert row["met"]["learned"] is False and "| no: 1 seed, no interval |" in line and "nan" not in line
