"""Step 3: the scene, checked against highway-env itself and against hand computation."""
import math

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork

import platoon  # noqa: F401  (registers platoon-overtaking-v0)
from platoon import env as penv
from platoon import observation, scenes, scripted, vehicles
from platoon.env import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, make_env
from platoon.rewards import RewardConfig, following_reward, headway_reward, speed_reward
from platoon.scenes import DENSITIES
from platoon.scripted import scripted_actions


def trajectory(env, seed, actions):
    """Positions, speeds and crash flags of every vehicle after each step."""
    env.reset(seed=seed)
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, np.array([[*v.position, v.speed, v.crashed] for v in env.road.vehicles])))
        if terminated or truncated:
            break
    return out


def test_registered_and_make_env():
    env = gym.make("platoon-overtaking-v0", config={"density": "middle"})
    assert isinstance(env.unwrapped, penv.PlatoonOvertakingEnv)
    assert env.unwrapped.config["density"] == "middle"
    assert make_env("high").config["density"] == "high"


def test_fast_observation_equals_highway_env():
    """highway-env's KinematicObservation is the oracle: equal arrays on many seeded episodes."""
    rng = np.random.default_rng(0)
    compared = 0
    for seed, density in enumerate(["low", "middle", "high"] * 3):
        fast = make_env(density, fast_observation=True, terminate_on_crash=False)
        slow = make_env(density, fast_observation=False, terminate_on_crash=False)
        o1, _ = fast.reset(seed=seed)
        o2, _ = slow.reset(seed=seed)
        np.testing.assert_array_equal(o1, o2)
        for t in range(25):
            # half the episodes random (crashes, odd states), half scripted (a platoon spread over both lanes)
            a = rng.integers(0, 5, 4) if seed % 2 else scripted_actions(fast)
            o1, r1, *_ = fast.step(a)
            o2, r2, *_ = slow.step(a)
            assert o1.dtype == o2.dtype == np.float32
            np.testing.assert_array_equal(o1, o2)
            assert r1 == r2
            compared += 1
    assert compared == 9 * 25


def test_observation_range_is_150_m():
    env = make_env("low", terminate_on_crash=False)
    env.reset(seed=3)
    ego = env.controlled_vehicles[0]
    # keep the leader and two HDVs: one at 149 m, one at 151 m ahead in the other lane
    hdv_in, hdv_out = env.hdvs[0], penv.IDMVehicle(env.road, [0.0, 0.0], speed=25.0)
    env.road.vehicles = [ego, hdv_in, hdv_out]
    env.controlled_vehicles = [ego]
    hdv_in.position = ego.position + np.array([149.0, 0.0])
    hdv_out.position = ego.position + np.array([-151.0, 0.0])
    obs = observation.FastKinematicObservation(env, 5, env.kinematics_config()["features_range"], 150.0).observe()
    assert obs.shape == (1, 5, 5)
    np.testing.assert_array_equal(obs[0, :, 0], [1, 1, 0, 0, 0])  # ego + the vehicle at 149 m only
    assert obs[0, 1, 1] == pytest.approx(149.0 / 150.0, abs=1e-6)  # x normalised by the 150 m range


def test_observation_shape_and_space():
    env = make_env("high")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 5, 5) and env.observation_space.contains(obs)
    # ego rows: presence 1, own (absolute) speed normalised by 2 * MAX_SPEED = 80 m/s
    np.testing.assert_array_equal(obs[:, 0, 0], 1.0)
    np.testing.assert_allclose(obs[:, 0, 3], 25.0 / 80.0, rtol=1e-6)


@pytest.mark.parametrize("density", list(DENSITIES))
def test_hdv_count_per_density(density):
    env = make_env(density)
    counts = set()
    for seed in range(40):
        _, info = env.reset(seed=seed)
        counts.add(info["n_hdv"])
        assert len(env.road.vehicles) == 4 + info["n_hdv"]
    assert counts == set(range(DENSITIES[density][0], DENSITIES[density][1] + 1))


def test_platoon_starts_in_the_right_lane_with_40_to_50_m_gaps_and_hdvs_ahead_or_beside():
    """Hand check of the spawn rules on 40 high-density resets (docs/deviations.md deviation 8)."""
    env = make_env("high")
    kinds, hdv_speed, hdv_target, gaps_seen = set(), [], [], []
    for seed in range(40):
        env.reset(seed=seed)
        x = np.array([v.position[0] for v in env.controlled_vehicles])
        # lane 1 is the right lane of two: LANE_RIGHT raises the lane index in highway-env
        assert {v.lane_index[2] for v in env.controlled_vehicles} == {1}
        assert [v.speed for v in env.controlled_vehicles] == [25.0] * 4 and x[-1] == 100.0
        gaps = x[:-1] - x[1:]  # leader first
        assert np.all((gaps >= 40.0) & (gaps <= 50.0))  # inside the 36-60 m safety distance
        gaps_seen.extend(gaps)
        taken = {0: [], 1: list(x)}
        for h in env.hdvs:
            lane, hx = h.lane_index[2], h.position[0]
            if 20.0 <= hx - x[0] <= 150.0:
                kinds.add(("ahead", lane))
            else:
                assert lane == 0 and x[-1] <= hx <= x[0]  # beside the platoon, in the other lane
                kinds.add(("beside", lane))
            assert all(abs(hx - other) >= 20.0 for other in taken[lane])  # 20 m spawn gap within a lane
            taken[lane].append(hx)
            hdv_speed.append(h.speed)
            hdv_target.append(h.target_speed)
    assert kinds == {("ahead", 0), ("ahead", 1), ("beside", 0)}
    # uniform draws over their whole ranges: HDV speed 20-30 m/s, target 20-25 m/s, gap 40-50 m
    for values, lo, hi in ((hdv_speed, 20.0, 30.0), (hdv_target, 20.0, 25.0), (gaps_seen, 40.0, 50.0)):
        span = hi - lo
        assert lo <= min(values) < lo + 0.1 * span and hi - 0.1 * span < max(values) <= hi


def test_truncated_after_100_steps():
    env = make_env("low", terminate_on_crash=False)
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step([IDLE] * 4)
        assert truncated == (t == 100)


def test_terminated_when_an_av_crashes():
    env = make_env("low")
    env.reset(seed=0)
    env.controlled_vehicles[1].position = env.controlled_vehicles[0].position + np.array([2.0, 0.0])
    _, _, terminated, truncated, info = env.step([IDLE] * 4)
    assert terminated and not truncated and info["crashed"]
    assert info["agents_terminated"][0] and info["agents_terminated"][1]
    assert info["rewards"]["r_c"][0] == -1.0 and info["collisions"] >= 2


def test_same_seed_same_trajectory():
    actions = np.random.default_rng(1).integers(0, 5, (40, 4))
    a = trajectory(make_env("high", terminate_on_crash=False), 7, actions)
    b = trajectory(make_env("high", terminate_on_crash=False), 7, actions)
    c = trajectory(make_env("high", terminate_on_crash=False), 8, actions)
    for (o1, r1, s1), (o2, r2, s2) in zip(a, b, strict=True):
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(s1, s2)
        assert r1 == r2
    assert not np.array_equal(a[0][2], c[0][2])


def test_narrowed_collision_check_equals_highway_env_road_step(monkeypatch):
    actions = np.random.default_rng(2).integers(0, 5, (60, 4))
    ours = trajectory(make_env("high", terminate_on_crash=False), 11, actions)
    monkeypatch.setattr(vehicles.PlatoonRoad, "step", Road.step)
    theirs = trajectory(make_env("high", terminate_on_crash=False), 11, actions)
    crashes = 0
    for (_, _, s1), (_, _, s2) in zip(ours, theirs, strict=True):
        np.testing.assert_array_equal(s1, s2)
        crashes += s1[:, 3].sum()
    assert crashes > 0  # random actions do crash, so the narrowed check was exercised


@pytest.mark.parametrize("density", DENSITIES)
def test_the_neighbour_search_on_plain_floats_equals_highway_envs(density):
    """highway-env's Road.neighbour_vehicles is the oracle: for every vehicle, on its own lane and on both lanes of
    the road, at every step of random-action episodes in the default scene (gap keeping asks at every simulation
    step), the same leader and follower."""
    env = make_env(density, **scenes.DEFAULT_ENV_CONFIG)
    rng, asked = np.random.default_rng(3), 0
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(40):
            road = env.road
            for v in road.vehicles:
                for lane_index in (None, ("0", "1", 0), ("0", "1", 1)):
                    ours, theirs = road.neighbour_vehicles(v, lane_index), Road.neighbour_vehicles(road, v, lane_index)
                    assert ours[0] is theirs[0] and ours[1] is theirs[1], (seed, lane_index)
                    asked += ours != (None, None)
            if any(env.step(rng.integers(0, 5, 4))[2:4]):
                break
    assert asked > 100  # most searches find someone


def test_the_neighbour_search_breaks_ties_and_leaves_other_lanes_as_highway_env_does():
    """Built by hand: two vehicles at exactly the same x ahead (and two behind) of one in lane 0; highway-env keeps
    the later one ahead and the earlier one behind. A vehicle beside the lane's edge (lateral 3.0 m from its centre:
    width 4 / 2 + margin 1) counts, one 3.01 m off does not. On a rotated road (not along x) highway-env's search
    runs as it is."""
    from highway_env.vehicle.kinematics import Vehicle

    for angle in (0.0, 0.3):
        network = vehicles.straight_road(2, 30) if angle == 0.0 else RoadNetwork.straight_road_network(2, angle=angle)
        road = vehicles.PlatoonRoad(network=network)
        lane = road.network.get_lane(("0", "1", 0))
        at = lambda s, lateral=0.0: Vehicle(road, lane.position(s, lateral))  # noqa: E731
        ego, a1, a2, b1, b2, edge, off = at(50), at(60), at(60), at(40), at(40), at(55, 3.0), at(45, 3.01)
        road.vehicles = [ego, a1, a2, b1, b2, edge, off]
        expected = Road.neighbour_vehicles(road, ego, ("0", "1", 0))
        assert road.neighbour_vehicles(ego, ("0", "1", 0)) == expected
        if angle == 0.0:
            assert expected == (edge, b1)  # the edge vehicle at 55 m is nearest ahead; off (45 m) is not seen
            road.vehicles = [ego, a1, a2, b1, b2, off]
            assert road.neighbour_vehicles(ego, ("0", "1", 0)) == (a2, b1) == Road.neighbour_vehicles(
                road, ego, ("0", "1", 0))


def test_along_x_lanes_project_as_highway_envs_straight_lanes():
    """StraightLane.local_coordinates is the oracle: on both lanes of the env's road, for positions ahead of,
    behind and beside each lane (lane 1's start is y = 4), the same floats, bit for bit."""
    env = make_env("middle")
    env.reset(seed=0)
    rng = np.random.default_rng(4)
    positions = np.column_stack([rng.uniform(-50, 10_050, 200), rng.uniform(-6, 10, 200)])
    positions[:4] = [[0.0, 0.0], [0.0, 4.0], [-0.5, 2.0], [1e-9, 4 - 1e-12]]
    for lane in env.road.network.graph["0"]["1"]:
        assert isinstance(lane, vehicles.AlongXLane)
        for p in positions:
            ours, theirs = lane.local_coordinates(p), StraightLane.local_coordinates(lane, p)
            assert ours == theirs and all(type(c) is float for c in ours), (p, ours, theirs)
    with pytest.raises(ValueError, match="runs along \\+x; this one's direction is"):
        vehicles.AlongXLane(np.array([0.0, 0.0]), np.array([100.0, 1.0]))


@pytest.mark.parametrize("scene", ["default", "default unshielded", "paper"])
def test_episodes_on_along_x_lanes_equal_those_on_highway_envs_lanes(monkeypatch, scene):
    """The whole env as the oracle: random-action episodes at high density on AlongXLane and with highway-env's
    StraightLane projection put back give the same positions, headings, speeds and rewards (crashes included,
    without the safety layers)."""
    config = scenes.scene_config(scene.split()[0], terminate_on_crash=False)
    config = scenes.unshielded(config) if "unshielded" in scene else config
    actions = np.random.default_rng(5).integers(0, 5, (60, 4))

    def states():
        env, out = make_env("high", **config), []
        env.reset(seed=12)
        for a in actions:
            _, reward, *_ = env.step(a)
            out.append([reward] + [[*v.position, v.heading, v.speed, v.crashed] for v in env.road.vehicles])
        return out

    ours = states()
    monkeypatch.setattr(vehicles.AlongXLane, "local_coordinates", StraightLane.local_coordinates)
    assert ours == states()
    if not config.get("safety_supervisor"):  # random actions crash: the crashes were compared too
        assert any(any(v[-1] for v in step[1:]) for step in ours)


def test_reward_terms_match_hand_computation():
    env = make_env("low")
    env.reset(seed=5)
    _, reward, _, _, info = env.step([IDLE] * 4)
    avs = env.controlled_vehicles
    rc = RewardConfig()
    for i, av in enumerate(avs):
        ahead = [v.position[0] - av.position[0] for v in env.road.vehicles
                 if v is not av and v.lane_index[2] == av.lane_index[2] and 0 < v.position[0] - av.position[0] < 150]
        d = min(ahead) if ahead else np.inf
        assert info["rewards"]["r_h"][i] == pytest.approx(headway_reward(d, av.speed))
        assert info["rewards"]["r_os"][i] == pytest.approx(speed_reward(av.speed))
        if i == 0:
            assert info["rewards"]["r_f"][i] == 0.0
        else:
            dx = avs[i - 1].position[0] - av.position[0]
            same = avs[i - 1].lane_index[2] == av.lane_index[2]
            assert info["rewards"]["r_f"][i] == pytest.approx(following_reward(dx, same))
        total = (rc.weights[0] * 0 + rc.weights[1] * info["rewards"]["r_os"][i]
                 + rc.weights[2] * info["rewards"]["r_h"][i] + rc.weights[3] * info["rewards"]["r_f"][i])
        assert info["rewards"]["total"][i] == pytest.approx(total)
    assert reward == pytest.approx(np.mean(info["agents_rewards"]))


def test_close_neighbours_by_hand():
    # AVs 0-3 in lane 1 at x = 100, 60, 20, -20; HDV (index 4) in lane 1 at 80; HDV (5) in lane 0 at 30.
    x = np.array([100.0, 60.0, 20.0, -20.0, 80.0, 30.0])
    lane = np.array([1, 1, 1, 1, 1, 0])
    nb = penv.PlatoonOvertakingEnv.close_neighbours(x, lane, 4)
    # AV0: front none, rear in lane 1 = HDV at 80 -> no AV; lane 0: rear = HDV 5 -> no AV
    # AV1: front = HDV 4, rear = AV2; lane 0: front = HDV 5 (30 < 60? no: 30 is behind) -> rear HDV 5
    # AV2: front = AV1, rear = AV3; lane 0: front = HDV 5
    # AV3: front = AV2; lane 0: front = HDV 5
    assert nb == [[], [2], [1, 3], [2]]


def test_local_reward_is_mean_over_ego_and_close_avs():
    env = make_env("low")
    env.reset(seed=2)
    _, _, _, _, info = env.step([IDLE] * 4)
    total = info["rewards"]["total"]
    s = env._snapshot()
    nb = env.close_neighbours(np.concatenate([s["av_x"], s["hdv_x"]]), np.concatenate([s["av_lane"], s["hdv_lane"]]), 4)
    for i in range(4):
        assert info["agents_rewards"][i] == pytest.approx(np.mean([total[j] for j in [i, *nb[i]]]))


def test_overtake_metric():
    env = make_env("low")
    env.reset(seed=0)
    _, _, _, _, info = env.step([IDLE] * 4)
    assert info["hdvs_to_pass"] == info["n_hdv"] and info["overtakes"] == 0
    rear = min(v.position[0] for v in env.controlled_vehicles)
    env.hdvs[0].position = np.array([rear - 30.0, 0.0])  # teleport behind the whole platoon, other lane
    _, _, _, _, info = env.step([IDLE] * 4)
    assert info["overtakes"] == 1 and info["overtakes_per_av"].tolist() == [1, 1, 1, 1]


def test_episode_metrics_by_hand():
    env = make_env("low", terminate_on_crash=False)
    env.reset(seed=4)
    speeds, cohesive = [], []
    for _ in range(5):
        _, _, _, _, info = env.step([IDLE] * 4)
        x = np.array([v.position[0] for v in env.controlled_vehicles])
        lanes = [v.lane_index[2] for v in env.controlled_vehicles]
        cohesive.append(len(set(lanes)) == 1 and np.all(np.abs(x[:-1] - x[1:]) <= 60))
        speeds.append(np.mean([v.speed for v in env.controlled_vehicles]))
    assert info["cohesion"] == pytest.approx(np.mean(cohesive))
    assert info["mean_speed"] == pytest.approx(np.mean(speeds))


@pytest.mark.parametrize("bad, error", [
    ({"densty": "low"}, KeyError), ({"density": "extreme"}, ValueError)])
def test_bad_config_names_the_problem(bad, error):
    with pytest.raises(error) as excinfo:
        make_env(**{"density": "low", **bad}) if "densty" in bad else make_env(bad["density"])
    message = str(excinfo.value)
    assert ("densty" in message and "density" in message) or ("extreme" in message and "middle" in message)


@pytest.mark.parametrize("action", [[1, 1, 1], [1, 1, 1, 5], [0.5, 1, 1, 1], "IDLE", 3, [[1, 1, 1, 1]], [-1, 0, 0, 0]])
def test_bad_action_says_what_is_expected(action):
    env = make_env("low")
    env.reset(seed=0)
    with pytest.raises((ValueError, TypeError), match="4 actions, each in 0..4"):
        env.step(action)


@pytest.mark.parametrize("action", [(1, 1, 1, 1), [0, 1, 2, 3], np.array([4, 3, 1, 1]), np.array([1.0, 1, 1, 1])])
def test_valid_action_forms(action):
    env = make_env("low")
    env.reset(seed=0)
    env.step(action)


def test_gymnasium_check_env():
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make("platoon-overtaking-v0").unwrapped, skip_render_check=True)


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from platoon.pettingzoo_env import parallel_env

    env = parallel_env(density="middle")
    parallel_api_test(env, num_cycles=120)
    obs, _ = env.reset(seed=0)
    assert sorted(obs) == ["av_0", "av_1", "av_2", "av_3"] and obs["av_0"].shape == (5, 5)


def test_scripted_platoon_passes_every_hdv_at_low_density():
    env = make_env("low")
    passed = 0
    episodes = 12
    for ep in range(episodes):
        env.reset(seed=1000 + ep)
        while True:
            _, _, terminated, truncated, info = env.step(scripted_actions(env))
            if terminated or truncated:
                break
        passed += info["overtakes"] == info["hdvs_to_pass"] and not info["crashed"]
    assert passed / episodes >= 0.8


def test_fig2_cases_occur():
    """Some episodes show an HDV cutting in between two AVs, all show an HDV beside the platoon."""
    env = make_env("high")
    cut_in = beside = 0
    for ep in range(30):
        env.reset(seed=1000 + ep)
        for _ in range(100):
            _, _, terminated, truncated, info = env.step(scripted_actions(env))
            if terminated or truncated:
                break
        cut_in += info["cut_ins"] > 0
        beside += info["beside_steps"] > 0
        if cut_in and beside:
            break
    assert cut_in and beside


def test_rgb_render_is_not_blank(tmp_path):
    env = make_env("low", render_mode="rgb_array")
    frames = penv.record_frames(env, scripted.scripted_policy, steps=6, every=3, seed=0)
    assert len(frames) == 3 and frames[0].ndim == 3 and frames[0].shape[2] == 3
    img = penv.save_frame_strip(frames, tmp_path / "strip.png")
    import matplotlib.image as mpimg

    back = mpimg.imread(tmp_path / "strip.png")
    assert back.shape[0] == img.shape[0]
    colours = {tuple(c) for c in frames[0].reshape(-1, 3)[::7]}
    assert frames[0].std() > 10 and len(colours) >= 4  # road, lane marks, AVs, HDVs
    with pytest.raises(ValueError, match="rgb_array"):
        penv.record_frames(make_env("low"), scripted.scripted_policy, steps=1)


def test_reward_config_from_dict_changes_the_headway_term():
    env = make_env("low", reward={"penalty_only": True})
    assert env.config["reward"] == RewardConfig(penalty_only=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step([IDLE] * 4)
    assert np.all(info["rewards"]["r_h"] <= 0.0)  # min(0, log(...)): a penalty only
    with pytest.raises(TypeError, match="RewardConfig"):
        make_env("low", reward=3)


# ---- hand-built scenes: the oracle is hand computation (Eq. 1, Eq. 9-13) or highway-env itself ----

place, scene, arrange = scripted.place, scripted.hand_scene, scripted.arrange  # step 3's hand-built scenes


def hand_total(v, d, dx, same_lane, crashed=False):
    """Eq. 13 with Eq. 9-12 written out (docs/paper.md §3 decisions), for one agent."""
    r_os = min(max((v - 20.0) / 10.0, 0.0), 1.0)
    r_h = math.log(min(max(d, 0.1), 150.0) / (1.2 * v)) if v > 0 else 0.0
    r_f = (0.3 * 0.25 * abs(dx) / 36.0 if abs(dx) <= 60.0 else 0.0) + (0.21 if same_lane else 0.0)
    return -200.0 * crashed + r_os + 4 * r_h + 5 * r_f


# lane 1: AV3 180, AV2 220, HDV1 250, AV0 330, HDV2 490 (160 m ahead of AV0: out of range)
# lane 0: HDV0 200, AV1 260
SNAPSHOT = {
    "av_x": np.array([330.0, 260.0, 220.0, 180.0]), "av_lane": np.array([1, 0, 1, 1]),
    "av_speed": np.array([30.0, 25.0, 20.0, 22.0]), "av_crashed": np.zeros(4, bool),
    "hdv_x": np.array([200.0, 250.0, 490.0]), "hdv_lane": np.array([0, 1, 1]),
}
# by hand: nearest vehicle ahead in the own lane within 150 m, centre to centre
SNAPSHOT_D = [np.inf, np.inf, 250.0 - 220.0, 220.0 - 180.0]
# by hand: immediate front/rear vehicle in the own and the adjacent lane, AVs only
SNAPSHOT_NB = [[1], [0], [1, 3], [2]]


def test_agent_terms_on_a_hand_made_snapshot():
    """Hand computation: d_headway, r_f (predecessor's lane, 60 m window, leader 0), local reward (Eq. 1)."""
    r = make_env("low")._agent_terms(SNAPSHOT)
    np.testing.assert_array_equal(r["d_headway"], SNAPSHOT_D)
    # r_f: AV1 70 m behind AV0 in the other lane -> 0; AV2 40 m behind AV1, other lane; AV3 40 m behind AV2, same lane
    np.testing.assert_allclose(r["r_f"], [0.0, 0.0, 0.3 * 0.25 * 40 / 36, 0.3 * 0.25 * 40 / 36 + 0.21], rtol=1e-12)
    same = [False, False, False, True]
    dx = [np.inf, 70.0, 40.0, 40.0]
    total = [hand_total(v, d, x, s) for v, d, x, s in zip(SNAPSHOT["av_speed"], SNAPSHOT_D, dx, same)]
    np.testing.assert_allclose(r["total"], total, rtol=1e-12)
    local = [np.mean([total[j] for j in [i, *SNAPSHOT_NB[i]]]) for i in range(4)]
    np.testing.assert_allclose(r["local"], local, rtol=1e-12)


def test_close_neighbours_include_the_adjacent_lane_only():
    """Hand computation: the hand-made snapshot, and a 3-lane road where lanes 0 and 2 are not adjacent."""
    x = np.concatenate([SNAPSHOT["av_x"], SNAPSHOT["hdv_x"]])
    lane = np.concatenate([SNAPSHOT["av_lane"], SNAPSHOT["hdv_lane"]])
    assert penv.PlatoonOvertakingEnv.close_neighbours(x, lane, 4) == SNAPSHOT_NB
    # AV0 lane 0 at 100, AV1 lane 2 at 90, AV2 lane 1 at 50, AV3 lane 0 at 0
    nb = penv.PlatoonOvertakingEnv.close_neighbours(np.array([100.0, 90.0, 50.0, 0.0]), np.array([0, 2, 1, 0]), 4)
    assert nb == [[2, 3], [2], [0, 1, 3], [0, 2]]


def test_step_rewards_follow_lanes_and_neighbours_of_a_placed_scene():
    """Hand computation on a scene placed after reset and stepped with IDLE (Eq. 1, Eq. 12's same-lane case)."""
    # AV0 lane 1 at 330, AV1 lane 0 at 260, AV2 lane 1 at 220, AV3 lane 1 at 180, HDV lane 0 at 200; all 25 m/s
    env = scene(make_env("low"), [(330.0, 1, 25.0), (260.0, 0, 25.0), (220.0, 1, 25.0), (180.0, 1, 25.0)],
                [(200.0, 0, 25.0)])
    _, reward, terminated, _, info = env.step([IDLE] * 4)
    avs, hdv = env.controlled_vehicles, env.hdvs[0]
    assert not terminated and [v.lane_index[2] for v in avs] == [1, 0, 1, 1] and hdv.lane_index[2] == 0
    x = [v.position[0] for v in avs]
    np.testing.assert_allclose(x, [355.0, 285.0, 245.0, 205.0])  # 25 m/s for 1 s
    assert x[3] < hdv.position[0] < x[1]
    np.testing.assert_allclose(info["rewards"]["r_f"], [0.0, 0.0, 0.3 * 0.25 * 40 / 36, 0.3 * 0.25 * 40 / 36 + 0.21])
    d = [np.inf, np.inf, x[0] - x[2], x[2] - x[3]]
    same = [False, False, False, True]
    dx = [np.inf, x[0] - x[1], x[1] - x[2], x[2] - x[3]]
    total = [hand_total(v.speed, *args) for v, *args in zip(avs, d, dx, same)]
    np.testing.assert_allclose(info["rewards"]["total"], total, rtol=1e-9)
    # V_i by hand: AV0 {AV2 behind, AV1 behind in lane 0}; AV1 {AV0 ahead, AV2 behind in lane 1}
    # AV2 {AV0 ahead, AV3 behind, AV1 ahead in lane 0}; AV3 {AV2 ahead; lane 0 ahead is the HDV}
    groups = [[0, 1, 2], [1, 0, 2], [2, 0, 1, 3], [3, 2]]
    local = [np.mean([total[j] for j in g]) for g in groups]
    np.testing.assert_allclose(info["agents_rewards"], local, rtol=1e-9)
    assert reward == pytest.approx(np.mean(local))


def test_one_decision_per_second_simulated_at_5_hz(monkeypatch):
    """Hand computation: 5 road steps of 0.2 s per env step; 25 m/s for 1 s moves an AV 25 m."""
    env = scene(make_env("low"), [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (250.0, 1, 25.0)], [])
    dts = []
    road_step = vehicles.PlatoonRoad.step
    monkeypatch.setattr(vehicles.PlatoonRoad, "step", lambda road, dt: (dts.append(dt), road_step(road, dt)))
    env.step([IDLE] * 4)
    assert dts == pytest.approx([0.2] * 5)
    np.testing.assert_allclose([v.position[0] for v in env.controlled_vehicles], [425.0, 375.0, 325.0, 275.0])


def test_100_step_limit_is_a_truncation_not_a_termination():
    """Hand count: 100 crash-free IDLE decisions (HDVs parked far ahead) end truncated, never terminated."""
    env = scene(make_env("low"), [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (250.0, 1, 25.0)], [])
    for t in range(1, 101):
        _, _, terminated, truncated, info = env.step([IDLE] * 4)
        assert not terminated and not info["crashed"] and truncated == (t == 100)


def test_crash_of_the_rear_av_alone_ends_the_episode_and_hdv_crashes_do_not():
    """Hand-placed overlaps: any AV crash terminates; a crash between two HDVs does not."""
    avs = [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (250.0, 1, 25.0)]
    env = scene(make_env("low"), avs, [(251.0, 1, 25.0)])  # an HDV on top of the rear AV
    _, _, terminated, truncated, info = env.step([IDLE] * 4)
    assert terminated and not truncated and info["agents_terminated"] == (False, False, False, True)
    assert info["collisions"] == 1 and info["rewards"]["r_c"].tolist() == [0, 0, 0, -1]
    env = scene(make_env("low"), avs, [(150.0, 0, 25.0), (151.0, 0, 25.0)])  # two HDVs on top of each other
    _, _, terminated, _, info = env.step([IDLE] * 4)
    assert all(h.crashed for h in env.hdvs) and not terminated and not info["crashed"]


def test_faster_and_slower_step_through_20_25_30():
    """highway-env's MDPVehicle is the oracle: from 25 m/s FASTER sets 30, SLOWER 20, and 30 is the top."""
    avs = [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (250.0, 1, 25.0)]
    env = scene(make_env("low"), avs, [])
    for av in env.controlled_vehicles:
        np.testing.assert_array_equal(av.target_speeds, [20.0, 25.0, 30.0])
    env.step([penv.FASTER, penv.FASTER, penv.SLOWER, IDLE])
    assert [av.target_speed for av in env.controlled_vehicles] == [30.0, 30.0, 20.0, 25.0]
    for _ in range(3):
        env.step([penv.FASTER] * 4)
    assert [av.target_speed for av in env.controlled_vehicles] == [30.0] * 4


@pytest.mark.parametrize("fast", [True, False])
def test_observation_by_hand(fast):
    """Hand computation: nearest 4 by |dx| (behind too), relative, x/150 m, y/8 m, v/80 m/s; ego row absolute."""
    # ego AV3 lane 1 at 100; AV2 140, AV1 200, AV0 245 (145 m ahead) in lane 1; HDVs at 120 (lane 0, heading
    # 0.1 rad, 20 m/s) and 70 (lane 1, behind)
    env = scene(make_env("low", fast_observation=fast), [(245.0, 1, 25.0), (200.0, 1, 24.0), (140.0, 1, 26.0),
                                                         (100.0, 1, 25.0)], [(120.0, 0, 20.0, 0.1), (70.0, 1, 22.0)])
    obs = env.observation_type.observe()[3]
    vx, vy = 20 * math.cos(0.1), 20 * math.sin(0.1)
    expected = [
        [1, 100 / 150, 4 / 8, 25 / 80, 0],                   # ego: absolute
        [1, 20 / 150, -4 / 8, (vx - 25) / 80, vy / 80],      # HDV 20 m ahead in the other lane
        [1, -30 / 150, 0, (22 - 25) / 80, 0],                # HDV 30 m behind
        [1, 40 / 150, 0, (26 - 25) / 80, 0],                 # AV2
        [1, 100 / 150, 0, (24 - 25) / 80, 0],                # AV1; AV0 at 145 m is the 6th vehicle: left out
    ]
    np.testing.assert_allclose(obs, expected, atol=1e-6)
    # the leader's ego row: x = 245 m is clipped to 1 (absolute, normalised by 150 m)
    assert env.observation_type.observe()[0, 0, 1] == 1.0


def test_swept_near_miss_is_still_checked_like_road_step():
    """highway-env's Road.step is the oracle on a pair inside the swept pre-check only (10 m apart, closing 30 m/s)."""
    from highway_env.vehicle.kinematics import Vehicle

    impacts = []
    for step in (vehicles.PlatoonRoad.step, Road.step):
        road = vehicles.PlatoonRoad(network=RoadNetwork.straight_road_network(2))
        rear = Vehicle(road, [0.0, 0.0], speed=30.0)
        front = Vehicle(road, [16.0, 0.0], speed=0.0)
        road.vehicles = [rear, front]
        step(road, 0.2)  # after the move 10 m apart: > half diagonals (5.4 m), < 5.4 m + 30 m/s * 0.2 s
        impacts.append((rear.impact, front.impact))
    assert impacts[1][0] is not None  # highway-env does see the coming impact
    for ours, theirs in zip(*impacts):
        np.testing.assert_array_equal(ours, theirs)


def test_overtake_counts_hdvs_that_started_ahead_of_the_rear_av_and_are_behind_every_av():
    """Hand counts: an HDV beside the platoon at spawn counts once behind every AV; one that started behind
    or is passed by only some AVs does not."""
    env = make_env("low")
    seed = next(s for s in range(100) if env.reset(seed=s) and  # an HDV spawned beside the platoon
                any(h.position[0] < env.controlled_vehicles[0].position[0] for h in env.hdvs))
    _, info = env.reset(seed=seed)
    assert info["hdvs_to_pass"] == info["n_hdv"]  # all ahead of the rear AV: beside or ahead of the leader
    avs = env.controlled_vehicles
    av_start = [v.position[0] for v in avs]
    k = next(k for k, h in enumerate(env.hdvs) if h.position[0] < av_start[0])
    started_ahead_of = [env.hdvs[k].position[0] > x for x in av_start]  # per AV, by hand
    for j, h in enumerate(env.hdvs):  # the others far ahead, never passed
        if j != k:
            place(env, h, 3000.0 + 100 * j, 0, 25.0)
    place(env, env.hdvs[k], (av_start[1] + av_start[2]) / 2, 0, 25.0)  # between AV1 and AV2, other lane
    _, _, _, _, info = env.step([IDLE] * 4)
    assert info["overtakes"] == 0
    assert info["overtakes_per_av"].tolist() == [int(a) for a in started_ahead_of[:2]] + [0, 0]
    place(env, env.hdvs[k], avs[-1].position[0] - 30.0, 0, 25.0)  # behind every AV
    _, _, _, _, info = env.step([IDLE] * 4)
    assert info["overtakes"] == 1 and info["overtakes_per_av"].tolist() == [int(a) for a in started_ahead_of]
    # HDVs that start behind the platoon (150-200 m behind the leader): nothing to pass, no overtake
    env = make_env("low", hdv_ahead=[-200.0, -150.0], hdv_beside_share=0.0)
    _, info = env.reset(seed=0)
    assert all(h.position[0] < env.controlled_vehicles[-1].position[0] for h in env.hdvs)
    _, _, _, _, info = env.step([IDLE] * 4)
    assert info["hdvs_to_pass"] == 0 and info["overtakes"] == 0 and info["overtakes_per_av"].tolist() == [0] * 4


def test_pettingzoo_crash_of_one_av_terminates_every_agent():
    """Hand-placed overlap on the wrapped env: one AV crashes, all four agents are terminated, none truncated."""
    from platoon.pettingzoo_env import parallel_env

    env = parallel_env(density="low")
    env.reset(seed=0)
    arrange(env.env, [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (250.0, 1, 25.0)], [(351.0, 1, 25.0)])
    _, _, terminations, truncations, infos = env.step({a: IDLE for a in env.agents})
    assert all(terminations.values()) and not any(truncations.values()) and env.agents == []
    assert [infos[f"av_{i}"]["crashed"] for i in range(4)] == [False, True, False, False]


SCENE_KEYS = ("density", "hdv_target_speed", "av_gap_keeping", "reward")


def scene_of(env):
    return {k: env.config[k] for k in SCENE_KEYS}


def test_pettingzoo_parallel_env_defaults_to_trains_scene_and_the_paper_preset_to_its():
    """One source of truth: the scenes are defined in platoon.scenes, and train (TrainConfig's default, PRESETS) and
    parallel_env read the same dicts. By hand: the default scene has HDVs at 15-20 m/s, gap keeping and the
    penalty-only r_h; the paper's has HDVs at 20-25 m/s, neither, and is make_env's own."""
    from platoon import madqn, scenes, settings
    from platoon.pettingzoo_env import parallel_env

    assert madqn.TrainConfig().env_config == scenes.DEFAULT_ENV_CONFIG and \
        scenes.SCENES["default"] is scenes.DEFAULT_ENV_CONFIG
    assert settings.PRESETS["paper"]["env_config"] is scenes.PAPER_ENV_CONFIG is scenes.SCENES["paper"]
    assert scenes.PAPER_ENV_CONFIG == {"hdv_target_speed": [20.0, 25.0], "av_gap_keeping": False,
                                     "reward": {"penalty_only": False}}
    train_default = make_env("low", **madqn.TrainConfig().env_config)
    train_paper = make_env("low", **madqn.TrainConfig(**settings.merge(settings.PRESETS["paper"], {})).env_config)
    assert scene_of(parallel_env().env) == scene_of(train_default) == {
        "density": "low", "hdv_target_speed": [15.0, 20.0], "av_gap_keeping": True,
        "reward": RewardConfig(penalty_only=True)}
    assert scene_of(parallel_env(preset="paper").env) == scene_of(train_paper) == scene_of(make_env("low"))
    assert scene_of(parallel_env(preset=None).env) == scene_of(make_env("low"))
    assert scene_of(parallel_env().env) != scene_of(make_env("low"))
    # the same episode as the env train makes: observations and local rewards step for step
    wrapped, plain = parallel_env(density="middle"), make_env("middle", **madqn.TrainConfig().env_config)
    obs, _ = wrapped.reset(seed=3)
    ref, _ = plain.reset(seed=3)
    for t in range(8):
        assert all(np.array_equal(obs[f"av_{i}"], ref[i]) for i in range(4))
        action = [FASTER, IDLE, SLOWER, LANE_LEFT][t % 4]
        obs, rewards, _, _, _ = wrapped.step({a: action for a in wrapped.agents})
        ref, _, _, _, info = plain.step([action] * 4)
        assert [rewards[f"av_{i}"] for i in range(4)] == list(info["agents_rewards"])


def test_pettingzoo_keys_go_on_top_of_the_preset_and_an_unknown_preset_is_one_line():
    from platoon.pettingzoo_env import PlatoonParallelEnv, parallel_env

    config = parallel_env(density="high", duration=7, reward={"k1": 0.5}).env.config
    assert config["density"] == "high" and config["duration"] == 7 and config["av_gap_keeping"] is True
    assert config["reward"] == RewardConfig(penalty_only=True, k1=0.5)  # the reward merges field by field
    assert PlatoonParallelEnv().env.config["hdv_target_speed"] == [15.0, 20.0]  # the class has the same default
    assert scenes.scene_config("paper", av_gap_keeping=True, reward=RewardConfig(k2=0.1)) == {
        "hdv_target_speed": [20.0, 25.0], "av_gap_keeping": True, "reward": RewardConfig(k2=0.1)}
    assert scenes.scene_config(None, duration=3) == {"duration": 3}
    assert scenes.DEFAULT_ENV_CONFIG == {"hdv_target_speed": [15.0, 20.0], "av_gap_keeping": True,
                                       "reward": {"penalty_only": True}, "av_flags": True,
                                       "safety_supervisor": True}  # left as it was
    for bad in ("Paper", "fast", 3):
        with pytest.raises(ValueError) as error:
            parallel_env(preset=bad)
        message = str(error.value)
        assert "\n" not in message and repr(bad) in message and "'default', 'paper'" in message


def test_pettingzoo_scene_of_the_sb3_learner_is_the_runs_own(monkeypatch):
    """SB3's vector env plays the scene `evaluate` plays for the same run: make_env's defaults plus env_config."""
    pytest.importorskip("stable_baselines3", reason="optional: pip install -r requirements-sb3.txt")
    pytest.importorskip("supersuit", reason="optional: pip install -r requirements-sb3.txt")
    from platoon import madqn, pettingzoo_env, sb3_learner, scenes

    made = []

    def spy(**kwargs):
        env = pettingzoo_env.parallel_env(**kwargs)
        made.append(env.env.config)
        return env

    monkeypatch.setattr(sb3_learner, "parallel_env", spy)
    for env_config in ({"hdv_target_speed": [15.0, 20.0]}, scenes.DEFAULT_ENV_CONFIG, scenes.PAPER_ENV_CONFIG):
        sb3_learner.build(madqn.TrainConfig(algo="madqn", density="middle", env_config=dict(env_config)))
        assert {k: made[-1][k] for k in SCENE_KEYS} == scene_of(make_env("middle", **env_config))


def test_snapshot_reads_the_current_lane_not_the_target_lane():
    """Hand-placed: an AV still in lane 1 while changing to lane 0 counts as in lane 1."""
    env = scene(make_env("low"), [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (250.0, 1, 25.0)], [])
    env.controlled_vehicles[2].target_lane_index = ("0", "1", 0)
    assert env._snapshot()["av_lane"].tolist() == [1, 1, 1, 1]


def test_hdvs_are_randomised_idm_mobil_and_avs_are_mdp_vehicles():
    """highway-env's classes and its IDMVehicle.DELTA_RANGE are the oracle for 'randomised behaviour'."""
    env = make_env("high")
    deltas = []
    for seed in range(10):
        env.reset(seed=seed)
        assert all(type(v) is penv.MDPVehicle for v in env.controlled_vehicles)
        assert all(type(h) is penv.IDMVehicle and h.enable_lane_change for h in env.hdvs)
        deltas += [vars(h).get("DELTA", penv.IDMVehicle.DELTA) for h in env.hdvs]
    lo, hi = penv.IDMVehicle.DELTA_RANGE
    assert all(lo <= d <= hi for d in deltas) and len(set(deltas)) == len(deltas)  # one draw per HDV


def test_step_metrics_of_a_placed_scene():
    """Hand counts: a cut-in counted once on entry, steps with an HDV beside, headway violations (d < 1.2 v)."""
    # AVs lane 1 at 400, 350, 300, 280; HDV A between AV0 and AV1 in lane 1, HDV B beside in lane 0
    env = scene(make_env("low"), [(400.0, 1, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (280.0, 1, 25.0)],
                [(375.0, 1, 25.0), (330.0, 0, 25.0)])
    for _ in range(2):
        _, _, terminated, _, info = env.step([IDLE] * 4)
        x = [v.position[0] for v in env.controlled_vehicles]
        assert not terminated and x[1] + 10 < env.hdvs[0].position[0] < x[0] - 10  # A stays between, no crash
        assert x[3] < env.hdvs[1].position[0] < x[0] and env.hdvs[1].lane_index[2] == 0
    # per step: AV1 (HDV A under 30 m ahead) and AV3 (AV2 20 m ahead at 25 m/s) are inside 1.2 s
    assert (info["cut_ins"], info["beside_steps"], info["headway_violations"], info["collisions"]) == (1, 2, 4, 0)
    place(env, env.hdvs[1], 5000.0, 0, 25.0)  # B gone: A, inside the platoon in its lane, is not beside it
    _, _, terminated, _, info = env.step([IDLE] * 4)
    assert not terminated and (info["cut_ins"], info["beside_steps"]) == (1, 2)


def test_gap_keeping_av_brakes_as_idms_interaction_term_toward_the_vehicle_ahead():
    """Oracle by hand: a = max(min(K_P (v* - v), a_max [1 - (s*/d)²]), -6), s* = d0 + v t_h + v Δv / (2 √(a_max b)),
    with IDM's a_max = 3, b = 5, d0 = 10 m, ACC_MAX = 6 (highway-env) and the paper's t_h = 1.2 s; no vehicle ahead:
    K_P only."""
    env = make_env("low", av_gap_keeping=True)
    env.reset(seed=0)
    av, hdv = env.controlled_vehicles[0], env.hdvs[0]
    assert isinstance(av, vehicles.GapKeepingMDPVehicle) and not isinstance(make_env("low").controlled_vehicles[0],
                                                                        vehicles.GapKeepingMDPVehicle)
    env.road.vehicles = [av, hdv]
    hdv.lane_index, hdv.lane, hdv.heading = av.lane_index, av.lane, 0.0
    av.speed, av.heading, av.target_speed = 27.0, 0.0, 30.0  # speed_control is called with av.target_speed
    a_max, b, d0, t_h = 3.0, 5.0, 5.0 + 5.0, 1.2
    p_control = av.KP_A * (30.0 - 27.0)
    for gap, hdv_speed in ((25.0, 18.0), (45.0, 27.0), (90.0, 27.0)):
        hdv.position, hdv.speed = av.position + np.array([gap, 0.0]), hdv_speed
        v, dv = 27.0, 27.0 - hdv_speed
        s_star = d0 + v * t_h + v * dv / (2 * np.sqrt(a_max * b))
        cap = a_max * (1 - (s_star / gap) ** 2)  # lane_distance_to is centre to centre
        assert av.speed_control(30.0) == pytest.approx(max(min(p_control, cap), -6.0), rel=1e-6)  # ACC_MAX
    av.target_speed = 28.0  # a gentler speed command, 1.67 m/s², is below the cap at 90 m: untouched
    assert av.speed_control(28.0) == pytest.approx(av.KP_A * 1.0) and av.KP_A * 1.0 < cap
    env.road.vehicles = [av]
    av.target_speed = 30.0
    assert av.speed_control(30.0) == pytest.approx(p_control)


def test_gap_keeping_stops_an_all_idle_platoon_from_crashing_into_slow_hdvs():
    """The physical reason for the option: without it a following AV brakes only when its agent says so."""
    crashes = {}
    for keep in (False, True):
        env = make_env("high", av_gap_keeping=keep, hdv_target_speed=[15.0, 20.0])
        crashes[keep] = 0
        for seed in range(6):
            env.reset(seed=seed)
            for _ in range(100):
                _, _, terminated, truncated, info = env.step([IDLE] * 4)
                if terminated or truncated:
                    break
            crashes[keep] += info["crashed"]
    assert crashes[True] == 0 and crashes[False] >= 4, crashes


def test_gap_keeping_brakes_at_most_6_m_s2_and_never_into_reverse():
    """IDMVehicle's own limit, ACC_MAX = 6 m/s²: an HDV 0.5 m ahead must not make the AV's speed explode (an
    unclipped (s*/d)² once drove a speed to -86,000 m/s); a standing AV does not reverse."""
    env = make_env("low", av_gap_keeping=True)
    env.reset(seed=0)
    av, hdv = env.controlled_vehicles[0], env.hdvs[0]
    env.road.vehicles = [av, hdv]
    hdv.lane_index, hdv.lane, hdv.heading, hdv.speed = av.lane_index, av.lane, 0.0, 20.0
    hdv.position = av.position + np.array([0.5, 0.0])
    av.speed, av.heading = 25.0, 0.0
    assert av.speed_control(av.target_speed) == -6.0
    av.speed = 0.0
    assert av.speed_control(av.target_speed) == 0.0
    rng, slowest = np.random.default_rng(0), np.inf
    env = make_env("high", av_gap_keeping=True, hdv_target_speed=[15.0, 20.0])
    for seed in range(8):
        env.reset(seed=seed)
        for _ in range(100):
            _, _, terminated, truncated, info = env.step(rng.integers(0, 5, 4))
            slowest = min(slowest, info["speeds"].min())
            if terminated or truncated:
                break
    assert 0.0 <= slowest


def drive(env, policy, steps=100):
    """Step a placed scene with `policy(env) -> actions` until it ends or `steps` decisions; -> the last info."""
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(policy(env))
        if terminated or truncated:
            break
    return info


def test_own_lane_overtakes_count_only_passes_of_hdvs_that_started_in_the_platoons_lane():
    """Hand-built scenes, hand counts. (a) A constant platoon (every AV IDLE at 25 m/s, lane 1) passes a 15 m/s HDV
    in the other lane: one HDV passed in any lane, none in its own lane (nothing there to pass). (b) The same HDV in
    the platoon's lane, 100 m ahead of the leader: the scripted platoon changes lane and passes it, 1 of 1; the
    constant platoon (AVs with gap keeping, so it brakes behind the HDV instead of crashing) passes 0 of 1."""
    avs = [(250.0, 1, 25.0), (200.0, 1, 25.0), (150.0, 1, 25.0), (100.0, 1, 25.0)]
    env = make_env("low", av_gap_keeping=True)
    scene(env, avs, [(300.0, 0, 15.0)]).mark_start()
    info = drive(env, lambda e: [IDLE] * 4)
    assert not info["crashed"]
    assert (info["hdvs_to_pass"], info["overtakes"]) == (1, 1)  # passed, in the other lane
    assert (info["own_lane_to_pass"], info["own_lane_overtakes"]) == (0, 0)
    for policy, passed in ((scripted_actions, 1), (lambda e: [IDLE] * 4, 0)):
        scene(env, avs, [(350.0, 1, 15.0)]).mark_start()
        midway = []  # own-lane counts while the HDV is between the leader and the rear AV: passed by some AVs only
        for _ in range(100):
            _, _, terminated, truncated, info = env.step(policy(env))
            rear, leader, hdv = (v.position[0] for v in (env.controlled_vehicles[-1], env.controlled_vehicles[0],
                                                          env.hdvs[0]))
            if rear < hdv < leader:
                midway.append(info["own_lane_overtakes"])
            if terminated or truncated:
                break
        assert not info["crashed"]
        assert (info["own_lane_to_pass"], info["own_lane_overtakes"]) == (1, passed)
        assert info["overtakes"] == passed
        assert midway == [0] * len(midway) and (len(midway) > 0) == (passed == 1)


def test_mark_start_counts_from_the_placed_scene():
    """Without mark_start a placed scene keeps the start of its reset (here: 1-2 random HDVs); with it, the hand
    placement: one HDV ahead in the platoon's lane, one behind the rear AV (nothing to pass)."""
    env = make_env("low")
    scene(env, [(250.0, 1, 25.0), (200.0, 1, 25.0), (150.0, 1, 25.0), (100.0, 1, 25.0)],
          [(400.0, 1, 20.0), (50.0, 0, 20.0)]).mark_start()
    _, _, _, _, info = env.step([IDLE] * 4)
    assert (info["hdvs_to_pass"], info["own_lane_to_pass"]) == (1, 1)


def test_av_flags_mark_the_observed_avs_in_the_presence_column():
    """By hand: the leader sees its follower 45 m behind (an AV: -1) and the HDV 50 m ahead (1); every other
    column is the observation without flags (highway-env's, tested above)."""
    avs, hdvs = [(250.0, 1, 20.0), (205.0, 1, 20.0), (160.0, 1, 20.0), (115.0, 1, 20.0)], [(300.0, 1, 15.0)]
    flagged = scene(make_env("low", av_flags=True), avs, hdvs).observation_type.observe()
    plain = scene(make_env("low"), avs, hdvs).observation_type.observe()
    assert flagged[0, :4, 0].tolist() == [1.0, -1.0, 1.0, -1.0]  # ego, AV1, the HDV, AV2
    assert plain[0, :4, 0].tolist() == [1.0, 1.0, 1.0, 1.0]
    np.testing.assert_array_equal(flagged[..., 1:], plain[..., 1:])
    np.testing.assert_array_equal(np.abs(flagged[..., 0]), plain[..., 0])
    with pytest.raises(ValueError, match="av_flags needs fast_observation"):
        make_env("low", av_flags=True, fast_observation=False)


def test_team_reward_gives_every_av_the_platoons_mean():
    """Oracle: the same placed scene without it, whose per-AV totals r_i (Eq. 13) the team reward averages."""
    avs, hdvs = [(400.0, 0, 25.0), (350.0, 1, 25.0), (300.0, 1, 25.0), (150.0, 1, 25.0)], [(420.0, 0, 20.0)]
    env = scene(make_env("low"), avs, hdvs)
    _, _, _, _, local = env.step([IDLE] * 4)
    team_env = scene(make_env("low", team_reward=True), avs, hdvs)
    _, reward, _, _, team = team_env.step([IDLE] * 4)
    mean = float(np.mean(local["rewards"]["total"]))
    assert team["agents_rewards"] == pytest.approx((mean,) * 4) and reward == pytest.approx(mean)
    assert len(set(np.round(local["agents_rewards"], 9))) > 1  # Eq. 1's local rewards differ here


def test_safety_supervisor_vetoes_only_lane_changes_into_a_conflict():
    """By hand, 1 s ahead at constant speed, the closest allowed centre distance 10 m: an HDV 2 m ahead in the
    left lane vetoes the leader's LANE_LEFT (executed as IDLE, the leader stays in lane 1); one 15 m behind closing
    at 10 m/s (5 m after 1 s) vetoes it too, and so does one 12 m ahead at 1 m/s, which the leader would pass
    through (12 m now, 12 m behind after 1 s); the same HDV at the leader's speed (15 m) or 150 m ahead does not.
    Without the supervisor the change goes ahead. The other actions pass unchanged."""
    avs = [(250.0, 1, 25.0), (200.0, 1, 25.0), (150.0, 1, 25.0), (100.0, 1, 25.0)]
    for hdv, vetoed in (((252.0, 0, 25.0), True), ((235.0, 0, 35.0), True), ((262.0, 0, 1.0), True),
                        ((235.0, 0, 25.0), False),
                        ((400.0, 0, 25.0), False)):
        env = scene(make_env("low", safety_supervisor=True), avs, [hdv])
        _, _, _, _, info = env.step([LANE_LEFT, FASTER, SLOWER, IDLE])
        assert list(info["action"]) == [IDLE if vetoed else LANE_LEFT, FASTER, SLOWER, IDLE], hdv
        assert (env.controlled_vehicles[0].target_lane_index[2] == 1) == vetoed
    env = scene(make_env("low"), avs, [(252.0, 0, 25.0)])
    _, _, _, _, info = env.step([LANE_LEFT, IDLE, IDLE, IDLE])
    assert info["action"][0] == LANE_LEFT and env.controlled_vehicles[0].target_lane_index[2] == 0


def test_the_safety_layers_are_counted_per_episode():
    """By hand. The supervisor: an HDV 2 m ahead of the leader in the left lane, at its speed, vetoes the leader's
    LANE_LEFT at every step (1 veto per step), while AV1's, 50 m behind it, goes ahead: 1, then 2 vetoes; a reset
    starts at 0; without the supervisor, 0. Gap keeping: the leader 15 m behind an HDV at 20 m/s, driving 25 m/s,
    has s* = 10 + 25 x 1.2 + 25 x 5 / (2 √15) = 56 m > 15 m, so the cap a_max [1 - (s*/d)²] < 0 = the IDLE speed
    command binds; the followers, 100 m apart at one speed, have cap 3 (1 - (40/100)²) = 2.52 > 0: 1 AV-step
    per step; without gap keeping, 0."""
    avs = [(250.0, 1, 25.0), (200.0, 1, 25.0), (150.0, 1, 25.0), (100.0, 1, 25.0)]
    env = scene(make_env("low", safety_supervisor=True), avs, [(252.0, 0, 25.0)])
    _, _, _, _, info = env.step([LANE_LEFT, LANE_LEFT, IDLE, IDLE])
    assert info["vetoes"] == 1 and list(info["action"]) == [IDLE, LANE_LEFT, IDLE, IDLE]
    _, _, _, _, info = env.step([LANE_LEFT, IDLE, IDLE, IDLE])
    assert info["vetoes"] == 2 and info["gap_keeping"] == 0  # no gap keeping in this scene
    _, info = env.reset(seed=0)
    assert info["vetoes"] == 0 and info["gap_keeping"] == 0
    env = scene(make_env("low"), avs, [(252.0, 0, 25.0)])
    assert env.step([LANE_LEFT, LANE_LEFT, IDLE, IDLE])[4]["vetoes"] == 0
    avs = [(400.0, 1, 25.0), (300.0, 1, 25.0), (200.0, 1, 25.0), (100.0, 1, 25.0)]
    for keep, per_step in ((True, 1), (False, 0)):
        env = scene(make_env("low", av_gap_keeping=keep), avs, [(415.0, 1, 20.0)])
        _, _, _, _, info = env.step([IDLE] * 4)
        assert info["gap_keeping"] == per_step, keep
        assert [v.gap_kept for v in env.controlled_vehicles] == [bool(keep), False, False, False] or not keep


def test_safety_supervisor_lets_an_allowed_change_claim_its_lane_and_leaves_edge_no_ops():
    """Three lanes: AV0 (lane 0) moves right into lane 1, then AV1 (lane 2, 5 m ahead of it) may not move left
    into the same lane; a LANE_LEFT in the leftmost lane is highway-env's no-op and is left as it is."""
    env = scene(make_env("low", lanes_count=3, safety_supervisor=True),
                [(250.0, 0, 25.0), (255.0, 2, 25.0), (150.0, 0, 25.0), (100.0, 2, 25.0)], [(600.0, 1, 25.0)])
    got = vehicles.supervise(env, np.array([LANE_RIGHT, LANE_LEFT, LANE_LEFT, IDLE]))
    assert got.tolist() == [LANE_RIGHT, IDLE, LANE_LEFT, IDLE]


def test_rollout_is_the_episode_loop_by_hand():
    """Oracle: the same episode stepped by hand (reset with the seed, step until terminated or truncated): the same
    observations, actions, rewards and end; `max_steps` stops it early."""
    env, policy = make_env("high"), scripted.scripted_policy
    steps = list(penv.rollout(env, policy, 7))
    obs, _ = env.reset(seed=7)
    for k, step in enumerate(steps):
        np.testing.assert_array_equal(step.obs, obs)
        action = policy(env, obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        np.testing.assert_array_equal(step.action, action)
        np.testing.assert_array_equal(step.next_obs, obs)
        assert (step.reward, step.terminated, step.truncated) == (reward, terminated, truncated)
        assert (terminated or truncated) == (k == len(steps) - 1)
    assert len(list(penv.rollout(env, policy, 7, max_steps=3))) == 3
