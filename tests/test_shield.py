"""Step 5c, the shield teaches (platoon.shield): which AVs the layers overrode, the penalty and the stored action
checked by hand on built scenes, and in Alg. 1's loop the stored action, the penalty and the curriculum's switch."""
import numpy as np
import pytest
import torch

from platoon import shield
from platoon.env import IDLE, LANE_LEFT, SLOWER, PlatoonOvertakingEnv, make_env
from platoon.madqn import TrainConfig, train
from platoon.replay import ReplayBuffer
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.scripted import hand_scene

AVS = [(250.0, 1, 25.0), (200.0, 1, 25.0), (150.0, 1, 25.0), (100.0, 1, 25.0)]  # lane 1, 50 m apart, 25 m/s
BESIDE = (252.0, 0, 25.0)  # 2 m ahead of the leader in the left lane: its LANE_LEFT is vetoed
CLOSE_AHEAD = (265.0, 1, 20.0)  # 15 m ahead of the leader in its lane, slower: gap keeping brakes the leader
SHIELD = dict(store_proposed=True, veto_penalty=10.0, gap_keeping_penalty=1.5)
OFF = dict(store_proposed=False, veto_penalty=0.0, gap_keeping_penalty=0.0)  # the shield before it taught
LOOP = dict(algo="madqn", density="high", episodes=3, demo_episodes=0, warmup_steps=10_000, eval_every=0,
            buffer_capacity=1_000, checkpoint_every=5, env_config={**DEFAULT_ENV_CONFIG, "duration": 15})


def scene(hdvs, **config):
    env = hand_scene(make_env("low", **{**DEFAULT_ENV_CONFIG, **config}), AVS, hdvs)
    env.mark_start()
    return env


def test_the_env_says_which_avs_each_layer_overrode():
    """By hand (the scenes of test_env's layer counts): the HDV beside the leader vetoes its LANE_LEFT, AV1's goes
    ahead; the HDV 15 m ahead, 5 m/s slower, has s* = 56 m > 15 m, so gap keeping brakes the leader alone, the
    followers 50 m apart at one speed keep theirs (cap 3 (1 - (40/50)²) > 0). The per-AV flags add up to the
    episode's counts."""
    env = scene([BESIDE, CLOSE_AHEAD])
    _, _, _, _, info = env.step([LANE_LEFT, LANE_LEFT, IDLE, IDLE])
    assert info["agents_vetoed"] == (True, False, False, False)
    assert info["agents_gap_kept"] == (True, False, False, False)
    assert info["vetoes"] == 1 and info["gap_keeping"] == 1
    _, _, _, _, info = env.step([IDLE, IDLE, IDLE, IDLE])
    assert info["agents_vetoed"] == (False,) * 4 and info["vetoes"] == 1
    assert info["agents_gap_kept"][0] and info["gap_keeping"] == 1 + sum(info["agents_gap_kept"])
    off = scene([BESIDE, CLOSE_AHEAD], safety_supervisor=False, av_gap_keeping=False)
    _, _, _, _, info = off.step([LANE_LEFT, LANE_LEFT, IDLE, IDLE])
    assert info["agents_vetoed"] == (False,) * 4 and info["agents_gap_kept"] == (False,) * 4
    _, info = env.reset(seed=0)
    assert info["agents_vetoed"] == (False,) * 4 and info["agents_gap_kept"] == (False,) * 4


def test_the_stored_reward_is_the_local_reward_minus_each_override_weighted_by_hand():
    """r'_0 = r_0 - 10 (veto) - 1.5 (gap keeping); r'_1..3 = r_1..3 (AV3's SLOWER brakes more than gap keeping
    would: its cap 3 (1 - (40/50)²) = 1.08 m/s² is above the controller's command). The stored action is the
    proposed LANE_LEFT with store_proposed, the executed IDLE without; no penalty with the options off."""
    env = scene([BESIDE, CLOSE_AHEAD])
    proposed = np.array([LANE_LEFT, LANE_LEFT, IDLE, SLOWER])
    _, _, _, _, info = env.step(proposed)
    r = np.array(info["agents_rewards"], dtype=np.float32)
    action, reward = shield.stored(proposed, info, TrainConfig(**SHIELD))
    assert action.tolist() == [LANE_LEFT, LANE_LEFT, IDLE, SLOWER] and action.dtype == np.int64
    assert reward.tolist() == pytest.approx([r[0] - 11.5, r[1], r[2], r[3]])
    action, reward = shield.stored(proposed, info, TrainConfig(**OFF))
    assert action.tolist() == [IDLE, LANE_LEFT, IDLE, SLOWER] and reward.tolist() == pytest.approx(r.tolist())
    action, _ = shield.stored(proposed, info, TrainConfig(**{**OFF, "veto_penalty": 10.0}))
    assert action.tolist() == [IDLE, LANE_LEFT, IDLE, SLOWER]  # a penalty alone keeps the executed action


@pytest.fixture
def spied(monkeypatch):
    """Every (proposed action, info) of the env's steps, every replay push, every reset's supervisor setting."""
    seen = {"steps": [], "pushes": [], "resets": []}
    step, push, reset = PlatoonOvertakingEnv.step, ReplayBuffer.push, PlatoonOvertakingEnv.reset

    def spy_step(self, action):
        out = step(self, action)
        seen["steps"].append((np.array(action), out[4]))
        return out

    def spy_push(self, obs, action, reward, next_obs, terminated):
        seen["pushes"].append((np.array(action), np.array(reward)))
        return push(self, obs, action, reward, next_obs, terminated)

    def spy_reset(self, *args, **kwargs):
        if kwargs.get("seed") is not None:  # an episode's (not the one make_env's constructor makes)
            seen["resets"].append((self.config["safety_supervisor"], self.config["av_gap_keeping"]))
        return reset(self, *args, **kwargs)

    monkeypatch.setattr(PlatoonOvertakingEnv, "step", spy_step)
    monkeypatch.setattr(ReplayBuffer, "push", spy_push)
    monkeypatch.setattr(PlatoonOvertakingEnv, "reset", spy_reset)
    return seen


@pytest.mark.parametrize("on", [True, False])
def test_alg_1_stores_the_proposed_action_and_the_penalty_only_when_the_options_are_on(spied, on):
    """MADQN at ε = 1 (random proposals) at high density: the supervisor vetoes some of them. Each replay row is
    the step's proposed action and r' with the options on, the executed action and the env's local reward off."""
    train(TrainConfig(**LOOP, **(SHIELD if on else OFF)), progress=False)
    assert len(spied["pushes"]) == len(spied["steps"]) > 0
    assert sum(sum(info["agents_vetoed"]) for _, info in spied["steps"]) > 0, "no veto: the test would say nothing"
    for (proposed, info), (action, reward) in zip(spied["steps"], spied["pushes"]):
        r = np.array(info["agents_rewards"], dtype=np.float32)
        penalty = (10.0 * np.array(info["agents_vetoed"]) + 1.5 * np.array(info["agents_gap_kept"])) if on else 0.0
        assert action.tolist() == (proposed if on else np.array(info["action"])).tolist()
        np.testing.assert_allclose(reward, r - penalty, rtol=0, atol=1e-4)


def test_the_curriculum_takes_the_layers_off_for_the_last_episodes(spied):
    """episodes 4, unshielded_episodes 1: episodes 0-2 on the run's scene (both layers on), episode 3 with both
    off, and none vetoed or braked there; unshielded_episodes 0 keeps them on throughout."""
    train(TrainConfig(**{**LOOP, "episodes": 4, "unshielded_episodes": 1}), progress=False)
    assert spied["resets"] == [(True, True)] * 3 + [(False, False)]
    last = [info for _, info in spied["steps"]][-1]
    assert last["vetoes"] == 0 and last["gap_keeping"] == 0
    spied["resets"].clear()
    train(TrainConfig(**{**LOOP, "episodes": 2}), progress=False)
    assert spied["resets"] == [(True, True)] * 2
    assert [shield.layers_on(TrainConfig(episodes=200, unshielded_episodes=50), e) for e in (0, 149, 150, 199)] == \
        [True, True, False, False]


@pytest.mark.parametrize("values, message", [
    ({"unshielded_episodes": 5, "env_config": {}}, "has none on"),
    ({"unshielded_episodes": 201}, "at most episodes"),
    ({"veto_penalty": -1.0}, ">= 0"),
    ({"store_proposed": "yes"}, "true or false"),
])
def test_a_shield_option_that_cannot_act_is_one_line(values, message):
    with pytest.raises(ValueError, match=message) as err:
        TrainConfig(**values)
    assert "\n" not in str(err.value)


def test_the_shield_teaches_nothing_where_no_layer_acts():
    """The teaching options are the default and act only through a layer: in the paper's scene (no layer) a run
    with them on stores the same transitions and ends with the same network as one with them off."""
    from platoon.scenes import PAPER_ENV_CONFIG

    paper = {**LOOP, "warmup_steps": 20, "batch_size": 8, "env_config": {**PAPER_ENV_CONFIG, "duration": 15}}
    on, off = (train(TrainConfig(**{**paper, **fields}), progress=False)
               for fields in (SHIELD, OFF))
    assert TrainConfig(**paper).store_proposed and on["config"].veto_penalty == 10.0  # the defaults teach
    assert [r["return"] for r in on["episodes"]] == [r["return"] for r in off["episodes"]]
    for name, weight in on["q_net"].state_dict().items():
        assert torch.equal(weight, off["q_net"].state_dict()[name]), name
