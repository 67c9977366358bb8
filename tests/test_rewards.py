"""Tests of platoon/rewards.py: hand-computed values, the undefined cases, bounds (hypothesis), bad input."""
import inspect
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from platoon.rewards import (RewardConfig, agent_rewards, collision_reward, following_reward, headway_reward,
                             local_reward, speed_reward, total_reward)

INF = np.inf
# r_h range for v in [v_min, v_max] = [20, 30]: [log(0.1 / (1.2 * 30)), log(150 / (1.2 * 20))]
R_H_LO, R_H_HI = math.log(0.1 / 36), math.log(150 / 24)
# r_f upper bound: 0.3 k1 (2 v_max) / (t_h v_max) + 0.7 k2
R_F_HI = 0.3 * 0.25 * 60 / 36 + 0.7 * 0.3
assert math.isclose(R_F_HI, 0.335)


def approx(x):
    return pytest.approx(x, rel=1e-12, abs=1e-12)


# ---- the constants: the paper's values, one source of truth ----

def test_config_holds_the_paper_constants():
    c = RewardConfig()
    assert (c.v_min, c.v_max, c.t_h, c.k1, c.k2) == (20.0, 30.0, 1.2, 0.25, 0.3)
    assert tuple(c.weights) == (200.0, 1.0, 4.0, 5.0)
    assert c.perception_range == 150.0
    assert 0 < c.d_floor <= 1.0
    assert c.penalty_only is False


@pytest.mark.parametrize("fn", [speed_reward, headway_reward, following_reward, total_reward])
def test_function_defaults_come_from_the_config(fn):
    c = RewardConfig()
    defaults = {name: p.default for name, p in inspect.signature(fn).parameters.items()
                if p.default is not inspect.Parameter.empty}
    assert defaults, fn
    for name, value in defaults.items():
        assert value == getattr(c, name), (fn.__name__, name)


@pytest.mark.parametrize("bad", [
    dict(v_min=30.0, v_max=20.0), dict(v_max=20.0), dict(t_h=0.0), dict(t_h=-1.0), dict(k1=-0.1),
    dict(perception_range=0.0), dict(d_floor=0.0), dict(d_floor=200.0), dict(weights=(1.0, 2.0, 3.0)),
    dict(weights=(200.0, 1.0, np.nan, 5.0)), dict(v_min=float("nan")),
])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        RewardConfig(**bad)


def test_config_rejects_non_bool_penalty_only():
    with pytest.raises(TypeError):
        RewardConfig(penalty_only="yes")


def test_config_is_frozen():
    with pytest.raises(AttributeError):
        RewardConfig().v_max = 40.0


# ---- r_os (Eq. 9) ----

@pytest.mark.parametrize("v, expected", [
    (25.0, (25 - 20) / (30 - 20)),   # 0.5
    (20.0, 0.0), (30.0, 1.0),
    (22.5, (22.5 - 20) / 10),        # 0.25
    (35.0, 1.0),                     # above v_max: clipped
    (10.0, 0.0), (0.0, 0.0), (-5.0, 0.0),  # below v_min: clipped
])
def test_speed_reward_hand_values(v, expected):
    assert speed_reward(v) == approx(expected)


def test_speed_reward_custom_range_and_types():
    # (15 - 10) / (20 - 10) = 0.5
    assert speed_reward(15.0, v_min=10.0, v_max=20.0) == approx(0.5)
    assert isinstance(speed_reward(25.0), np.floating)
    out = speed_reward([[20.0, 25.0, 40.0]])
    assert isinstance(out, np.ndarray) and out.shape == (1, 3) and out.dtype == np.float64
    np.testing.assert_allclose(out, [[0.0, 0.5, 1.0]])


def test_speed_reward_bad_input():
    for bad in (np.nan, np.inf, None, [25.0, np.nan]):
        with pytest.raises(ValueError):
            speed_reward(bad)
    with pytest.raises(TypeError):
        speed_reward("fast")
    with pytest.raises(ValueError):
        speed_reward(25.0, v_min=30.0, v_max=30.0)


# ---- r_c (Eq. 10) ----

def test_collision_reward():
    assert collision_reward(True) == -1.0
    assert collision_reward(False) == 0.0
    assert isinstance(collision_reward(True), np.floating)
    np.testing.assert_array_equal(collision_reward([True, False, False, True]), [-1.0, 0.0, 0.0, -1.0])
    np.testing.assert_array_equal(collision_reward(np.zeros((2, 2), bool)), np.zeros((2, 2)))


@pytest.mark.parametrize("bad", [1, 0, 1.0, [0, 1], "yes"])
def test_collision_reward_needs_bools(bad):
    with pytest.raises(TypeError):
        collision_reward(bad)


# ---- r_h (Eq. 11) ----

@pytest.mark.parametrize("d, v, expected", [
    (36.0, 25.0, math.log(36 / (1.2 * 25))),     # log(1.2) = 0.182: headway 1.44 s > t_h
    (36.0, 30.0, 0.0),                            # exactly t_h = 1.2 s at v_max
    (12.0, 25.0, math.log(12 / (1.2 * 25))),     # headway 0.48 s: penalised
    (150.0, 20.0, math.log(150 / (1.2 * 20))),   # at the perception range
    (200.0, 30.0, math.log(150 / (1.2 * 30))),   # beyond the range: clipped to 150 m
    (INF, 30.0, math.log(150 / (1.2 * 30))),     # no vehicle ahead: the range, log(150/36) = 1.427
    (0.0, 25.0, math.log(0.1 / (1.2 * 25))),     # d = 0: floored at d_floor = 0.1 m
    (-5.0, 25.0, math.log(0.1 / (1.2 * 25))),    # d < 0: floored too
    (36.0, 0.0, 0.0),                             # v = 0: r_h = 0
    (36.0, -3.0, 0.0),                            # v < 0: r_h = 0
    (INF, 0.0, 0.0),
])
def test_headway_reward_hand_values(d, v, expected):
    assert headway_reward(d, v) == approx(expected)


def test_headway_reward_penalty_only():
    # min(0, log(36 / 30)) = 0: a long headway is not rewarded
    assert headway_reward(36.0, 25.0, penalty_only=True) == 0.0
    assert headway_reward(INF, 25.0, penalty_only=True) == 0.0
    # min(0, log(12 / 30)) = log(0.4): a short one is penalised as in the literal form
    assert headway_reward(12.0, 25.0, penalty_only=True) == approx(math.log(12 / 30))
    assert headway_reward(12.0, 0.0, penalty_only=True) == 0.0


def test_headway_reward_custom_constants():
    # log(min(100, 80) / (2 * 10)) = log(4)
    assert headway_reward(100.0, 10.0, t_h=2.0, perception_range=80.0) == approx(math.log(4.0))
    # log(max(-1, 0.5) / (1.2 * 10)) = log(0.5 / 12)
    assert headway_reward(-1.0, 10.0, d_floor=0.5) == approx(math.log(0.5 / 12))


def test_headway_reward_broadcasts():
    d = np.array([[10.0], [36.0], [INF]])  # (3, 1)
    v = np.array([20.0, 30.0])              # (2,)
    out = headway_reward(d, v)
    assert out.shape == (3, 2) and out.dtype == np.float64
    expected = [[math.log(min(di, 150) / (1.2 * vj)) for vj in v] for di in d[:, 0]]
    np.testing.assert_allclose(out, expected, rtol=1e-12)
    assert isinstance(headway_reward(36.0, 25.0), np.floating)


def test_headway_reward_is_finite_for_extreme_speeds():
    tiny = np.nextafter(0.0, 1.0)  # 5e-324, the smallest positive float64
    r = headway_reward(INF, tiny)
    # log(150) - log(1.2) - log(5e-324) = 749.27
    assert np.isfinite(r) and r == approx(math.log(150) - math.log(1.2) - math.log(tiny))
    huge = np.finfo(float).max
    r = headway_reward(0.0, huge)
    assert np.isfinite(r) and r == approx(math.log(0.1) - math.log(1.2) - math.log(huge))


@pytest.mark.parametrize("d, v", [(np.nan, 25.0), (None, 25.0), (-INF, 25.0), ([36.0, np.nan], 25.0),
                                  (36.0, np.nan), (36.0, INF), (36.0, -INF)])
def test_headway_reward_rejects_nan_and_bad_infinities(d, v):
    with pytest.raises(ValueError):
        headway_reward(d, v)


@pytest.mark.parametrize("bad", [dict(t_h=0.0), dict(perception_range=-1.0), dict(d_floor=0.0),
                                 dict(d_floor=200.0), dict(t_h=np.inf)])
def test_headway_reward_rejects_bad_constants(bad):
    with pytest.raises(ValueError):
        headway_reward(36.0, 25.0, **bad)


# ---- r_f (Eq. 12) ----

@pytest.mark.parametrize("dx, same_lane, expected", [
    (30.0, True, 0.3 * 0.25 * 30 / (1.2 * 30) + 0.7 * 0.3),   # 0.0625 + 0.21: the two cases add up
    (30.0, False, 0.3 * 0.25 * 30 / (1.2 * 30)),               # 0.0625
    (-30.0, True, 0.3 * 0.25 * 30 / (1.2 * 30) + 0.7 * 0.3),  # |dx|: predecessor behind counts alike
    (60.0, True, 0.3 * 0.25 * 60 / (1.2 * 30) + 0.7 * 0.3),   # dx = 2 v_max exactly: inside, 0.335
    (-60.0, False, 0.3 * 0.25 * 60 / (1.2 * 30)),             # 0.125
    (60.001, True, 0.7 * 0.3),                                 # just beyond 2 v_max: lane part only
    (100.0, False, 0.0),
    (0.0, True, 0.7 * 0.3),
    (36.0, False, 0.3 * 0.25 * 36 / (1.2 * 30)),              # edge of the danger distance: 0.075
    (INF, False, 0.0),                                         # no predecessor (leader)
])
def test_following_reward_hand_values(dx, same_lane, expected):
    assert following_reward(dx, same_lane) == approx(expected)


def test_following_reward_custom_constants_and_arrays():
    # 0.3 * 1 * 20 / (2 * 10) + 0.7 * 1 = 0.3 + 0.7 ; window 2 v_max = 20 m
    assert following_reward(20.0, True, k1=1.0, k2=1.0, t_h=2.0, v_max=10.0) == approx(1.0)
    assert following_reward(21.0, False, k1=1.0, k2=1.0, t_h=2.0, v_max=10.0) == 0.0
    out = following_reward(np.array([40.0, 40.0, INF]), np.array([True, False, False]))
    np.testing.assert_allclose(out, [0.3 * 0.25 * 40 / 36 + 0.21, 0.3 * 0.25 * 40 / 36, 0.0], rtol=1e-12)
    assert isinstance(following_reward(40.0, True), np.floating)


def test_following_reward_bad_input():
    with pytest.raises(ValueError, match="no predecessor"):
        following_reward(INF, True)
    for bad in (np.nan, None, -INF):
        with pytest.raises(ValueError):
            following_reward(bad, False)
    with pytest.raises(TypeError):
        following_reward(30.0, 1)
    with pytest.raises(ValueError):
        following_reward(30.0, True, k1=-1.0)
    with pytest.raises(ValueError):
        following_reward(30.0, True, v_max=0.0)


# ---- total reward (Eq. 13) and agent_rewards ----

def test_total_reward_hand_values():
    r_h = math.log(36 / (1.2 * 25))
    r_f = 0.3 * 0.25 * 40 / (1.2 * 30) + 0.7 * 0.3
    # 200 * 0 + 1 * 0.5 + 4 * 0.18232 + 5 * 0.29333 = 2.69595
    assert total_reward(0.0, 0.5, r_h, r_f) == approx(0.5 + 4 * r_h + 5 * r_f)
    assert total_reward(0.0, 0.5, r_h, r_f) == pytest.approx(2.69595, abs=1e-5)
    # a crash: -200 + 1 * 1 + 4 * log(0.1 / 36) + 5 * 0.21
    expected = -200 + 1 + 4 * math.log(0.1 / 36) + 1.05
    assert total_reward(-1.0, 1.0, math.log(0.1 / 36), 0.21) == approx(expected)
    # custom weights (1, 2, 3, 4): -1 + 2 * 0.5 + 3 * 1 + 4 * 0.25 = 4
    assert total_reward(-1.0, 0.5, 1.0, 0.25, weights=(1.0, 2.0, 3.0, 4.0)) == approx(4.0)
    out = total_reward(np.array([0.0, -1.0]), 0.5, 0.0, 0.0)
    np.testing.assert_allclose(out, [0.5, -199.5])


def test_total_reward_bad_input():
    with pytest.raises(ValueError):
        total_reward(0.0, 0.5, 0.0, 0.0, weights=(200.0, 1.0, 4.0))
    with pytest.raises(ValueError):
        total_reward(0.0, 0.5, np.nan, 0.0)
    with pytest.raises(ValueError):
        total_reward(0.0, np.inf, 0.0, 0.0)


def test_agent_rewards_hand_values():
    # agent 0: leader, 30 m/s, empty lane; agent 1: 25 m/s, 36 m behind agent 0 in its lane; agent 2 crashed
    r = agent_rewards(speed=[30.0, 25.0, 22.0], crashed=[False, False, True], d_headway=[INF, 36.0, -1.0],
                      dx_pred=[INF, 36.0, 10.0], same_lane_pred=[False, True, False])
    assert set(r) == {"r_c", "r_os", "r_h", "r_f", "total"}
    np.testing.assert_allclose(r["r_c"], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(r["r_os"], [1.0, 0.5, 0.2], rtol=1e-12)
    r_h = [math.log(150 / 36), math.log(36 / 30), math.log(0.1 / (1.2 * 22))]
    np.testing.assert_allclose(r["r_h"], r_h, rtol=1e-12)
    r_f = [0.0, 0.3 * 0.25 * 36 / 36 + 0.21, 0.3 * 0.25 * 10 / 36]
    np.testing.assert_allclose(r["r_f"], r_f, rtol=1e-12)
    total = [1.0 + 4 * r_h[0], 0.5 + 4 * r_h[1] + 5 * r_f[1], -200 + 0.2 + 4 * r_h[2] + 5 * r_f[2]]
    np.testing.assert_allclose(r["total"], total, rtol=1e-12)


def test_agent_rewards_uses_the_config():
    c = RewardConfig(penalty_only=True, weights=(0.0, 0.0, 1.0, 0.0))
    r = agent_rewards(25.0, False, INF, INF, False, config=c)
    # min(0, log(150 / 30)) = 0 under the penalty-only form, and the total is 1 * r_h
    assert r["r_h"] == 0.0 and r["total"] == 0.0
    r = agent_rewards(25.0, False, INF, INF, False)
    assert r["total"] == approx(0.5 + 4 * math.log(150 / 30))
    with pytest.raises(TypeError):
        agent_rewards(25.0, False, INF, INF, False, config={"penalty_only": True})


# ---- local reward (Eq. 1) ----

def test_local_reward_four_agents():
    rewards = [1.0, 2.0, 3.0, 10.0]
    # a chain 0-1-2-3
    neighbours = [[1], [0, 2], [1, 3], [2]]
    expected = [(1 + 2) / 2, (2 + 1 + 3) / 3, (3 + 2 + 10) / 3, (10 + 3) / 2]
    np.testing.assert_allclose(local_reward(rewards, neighbours), expected, rtol=1e-12)
    # asymmetric lists, an agent without neighbours, numpy indices
    neighbours = [[3, 1, 2], [], [np.int64(0)], [1]]
    expected = [(1 + 10 + 2 + 3) / 4, 2.0, (3 + 1) / 2, (10 + 2) / 2]
    out = local_reward(np.array(rewards), neighbours)
    assert out.shape == (4,) and out.dtype == np.float64
    np.testing.assert_allclose(out, expected, rtol=1e-12)


def test_local_reward_bad_input():
    r = [1.0, 2.0, 3.0, 10.0]
    with pytest.raises(ValueError, match="one list per agent"):
        local_reward(r, [[1], [0], [1]])
    with pytest.raises(ValueError, match="lie in"):
        local_reward(r, [[4], [], [], []])
    with pytest.raises(ValueError, match="lie in"):
        local_reward(r, [[-1], [], [], []])
    with pytest.raises(ValueError, match="ego"):
        local_reward(r, [[0, 1], [], [], []])
    with pytest.raises(ValueError, match="repeats"):
        local_reward(r, [[1, 1], [], [], []])
    with pytest.raises(ValueError, match="shape"):
        local_reward([r], [[], [], [], []])
    with pytest.raises(ValueError):
        local_reward([1.0, np.nan], [[], []])
    with pytest.raises(TypeError):
        local_reward(r, [[1.0], [], [], []])
    with pytest.raises(TypeError):
        local_reward(r, [[True], [], [], []])


# ---- properties: every term finite and inside its documented bounds ----

# |v| >= 1 mm/s: the plain-float oracle below overflows for tinier v (the extreme-float test covers those)
speeds = st.one_of(st.just(0.0), st.floats(-50.0, -1e-3), st.floats(1e-3, 60.0))
env_speeds = st.floats(20.0, 30.0)
gaps = st.one_of(st.floats(-100.0, 400.0), st.just(INF))
any_float = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(v=speeds, d=gaps, dx=gaps, same_lane=st.booleans(), crashed=st.booleans())
def test_terms_match_the_formulas_in_sensible_ranges(v, d, dx, same_lane, crashed):
    same_lane = same_lane and math.isfinite(dx)
    r = agent_rewards(v, crashed, d, dx, same_lane)
    assert all(np.isfinite(x) for x in r.values())
    # independent scalar oracle of each term
    assert r["r_os"] == approx(min(max((v - 20) / 10, 0.0), 1.0))
    assert r["r_c"] == (-1.0 if crashed else 0.0)
    r_h = math.log(min(max(d, 0.1), 150.0) / (1.2 * v)) if v > 0 else 0.0
    assert r["r_h"] == pytest.approx(r_h, rel=1e-9, abs=1e-9)
    r_f = (0.3 * 0.25 * abs(dx) / 36 if abs(dx) <= 60 else 0.0) + (0.21 if same_lane else 0.0)
    assert r["r_f"] == pytest.approx(r_f, rel=1e-12, abs=1e-12)
    assert 0.0 <= r["r_os"] <= 1.0 and 0.0 <= r["r_f"] <= R_F_HI + 1e-15


@settings(max_examples=200, deadline=None)
@given(v=env_speeds, d=gaps, dx=gaps, same_lane=st.booleans(), crashed=st.booleans(),
       penalty_only=st.booleans())
def test_bounds_at_env_speeds(v, d, dx, same_lane, crashed, penalty_only):
    same_lane = same_lane and math.isfinite(dx)
    r = agent_rewards(v, crashed, d, dx, same_lane, config=RewardConfig(penalty_only=penalty_only))
    assert R_H_LO - 1e-12 <= r["r_h"] <= (0.0 if penalty_only else R_H_HI + 1e-12)
    # total in [-200 + 4 log(0.1/36), 1 + 4 log(150/24) + 5 * 0.335] = [-223.54, 10.01]
    assert -200 + 4 * R_H_LO - 1e-9 <= r["total"] <= 1 + 4 * R_H_HI + 5 * R_F_HI + 1e-9


@settings(max_examples=300, deadline=None)
@given(v=any_float, d=st.one_of(any_float, st.just(INF)), dx=st.one_of(any_float, st.just(INF)),
       same_lane=st.booleans(), crashed=st.booleans(), penalty_only=st.booleans())
def test_every_term_is_finite_for_extreme_floats(v, d, dx, same_lane, crashed, penalty_only):
    same_lane = same_lane and math.isfinite(dx)
    r = agent_rewards(v, crashed, d, dx, same_lane, config=RewardConfig(penalty_only=penalty_only))
    assert all(np.isfinite(x) for x in r.values()), r
    assert 0.0 <= r["r_os"] <= 1.0
    assert r["r_c"] in (-1.0, 0.0)
    assert 0.0 <= r["r_f"] <= R_F_HI + 1e-15
    if v > 0:
        # log(d_floor / (t_h v)) <= r_h <= log(range / (t_h v)), both min(0, .) if penalty_only;
        # in log space so that the bounds themselves are finite
        lo = math.log(0.1) - math.log(1.2) - math.log(v)
        hi = math.log(150.0) - math.log(1.2) - math.log(v)
        lo, hi = (min(lo, 0.0), min(hi, 0.0)) if penalty_only else (lo, hi)
        assert lo - 1e-9 <= r["r_h"] <= hi + 1e-9
    else:
        assert r["r_h"] == 0.0


@settings(max_examples=50, deadline=None)
@given(v=st.lists(speeds, min_size=1, max_size=6), data=st.data())
def test_arrays_equal_elementwise_scalars(v, data):
    n = len(v)
    d = data.draw(st.lists(gaps, min_size=n, max_size=n))
    dx = data.draw(st.lists(gaps, min_size=n, max_size=n))
    lane = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    lane = [s and math.isfinite(x) for s, x in zip(lane, dx)]
    crashed = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    r = agent_rewards(v, crashed, d, dx, lane)
    for i in range(n):
        ri = agent_rewards(v[i], crashed[i], d[i], dx[i], lane[i])
        for key in r:
            assert r[key][i] == ri[key]


@settings(max_examples=100, deadline=None)
@given(rewards=st.lists(st.floats(-300.0, 20.0), min_size=1, max_size=8), data=st.data())
def test_local_reward_is_a_mean_of_the_group(rewards, data):
    n = len(rewards)
    neighbours = [data.draw(st.lists(st.sampled_from([j for j in range(n) if j != i]), unique=True))
                  if n > 1 else [] for i in range(n)]
    out = local_reward(rewards, neighbours)
    for i in range(n):
        group = [rewards[i]] + [rewards[j] for j in neighbours[i]]
        assert out[i] == pytest.approx(math.fsum(group) / len(group), rel=1e-12, abs=1e-12)
        assert min(group) - 1e-12 <= out[i] <= max(group) + 1e-12
