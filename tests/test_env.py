"""Step 3: the scene, checked against highway-env itself and against hand computation."""
import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import Road

import platoon  # noqa: F401  (registers platoon-overtaking-v0)
from platoon import env as penv
from platoon.env import DENSITIES, IDLE, make_env, scripted_actions
from platoon.rewards import RewardConfig, following_reward, headway_reward, speed_reward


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
    obs = penv.FastKinematicObservation(env, 5, env.kinematics_config()["features_range"], 150.0).observe()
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


def test_platoon_starts_in_one_lane_within_safety_distance_and_hdvs_ahead_or_beside():
    env = make_env("high")
    for seed in range(20):
        env.reset(seed=seed)
        x = np.array([v.position[0] for v in env.controlled_vehicles])
        lanes = {v.lane_index[2] for v in env.controlled_vehicles}
        assert lanes == {env.config["platoon_lane"]}
        gaps = x[:-1] - x[1:]
        assert np.all((gaps >= 36.0) & (gaps <= 60.0))  # inside the 36-60 m safety distance
        for h in env.hdvs:
            assert h.position[0] > x[-1]  # ahead of the rear AV
            if h.lane_index[2] == env.config["platoon_lane"]:
                assert h.position[0] > x[0]  # never inside the platoon at spawn
            assert 20.0 <= h.speed <= 30.0 and h.target_speed < env.config["target_speeds"][-1]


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
    monkeypatch.setattr(penv.PlatoonRoad, "step", Road.step)
    theirs = trajectory(make_env("high", terminate_on_crash=False), 11, actions)
    crashes = 0
    for (_, _, s1), (_, _, s2) in zip(ours, theirs, strict=True):
        np.testing.assert_array_equal(s1, s2)
        crashes += s1[:, 3].sum()
    assert crashes > 0  # random actions do crash, so the narrowed check was exercised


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
            assert info["rewards"]["r_f"][i] == pytest.approx(following_reward(dx, True))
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
    frames = penv.record_frames(env, steps=6, every=3, seed=0)
    assert len(frames) == 3 and frames[0].ndim == 3 and frames[0].shape[2] == 3
    img = penv.save_frame_strip(frames, tmp_path / "strip.png")
    import matplotlib.image as mpimg

    back = mpimg.imread(tmp_path / "strip.png")
    assert back.shape[0] == img.shape[0]
    colours = {tuple(c) for c in frames[0].reshape(-1, 3)[::7]}
    assert frames[0].std() > 10 and len(colours) >= 4  # road, lane marks, AVs, HDVs
    with pytest.raises(ValueError, match="rgb_array"):
        penv.record_frames(make_env("low"), steps=1)


def test_reward_config_from_dict_changes_the_headway_term():
    env = make_env("low", reward={"penalty_only": True})
    assert env.config["reward"] == RewardConfig(penalty_only=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step([IDLE] * 4)
    assert np.all(info["rewards"]["r_h"] <= 0.0)  # min(0, log(...)): a penalty only
    with pytest.raises(TypeError, match="RewardConfig"):
        make_env("low", reward=3)
