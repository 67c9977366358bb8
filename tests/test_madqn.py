"""Step 5: the Q-network, Alg. 1's pieces checked by hand, and the training loop's run/stop/resume behaviour."""
import csv
import json

import numpy as np
import pytest
import torch
from torch import nn

from platoon import madqn
from platoon.madqn import CheckpointError, QNetwork, TrainConfig, epsilon, td_target, train
from platoon.noisy import NoisyLinear
from platoon.replay import Batch

TINY = dict(episodes=4, warmup_steps=20, batch_size=16, buffer_capacity=1_000, target_period=7, eval_every=2,
            eval_seeds=(100,), checkpoint_every=2, env_config={"duration": 10})


def rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def test_network_shapes_and_layer_types():
    obs = torch.rand(7, 5, 5)
    for noisy, kind in ((True, NoisyLinear), (False, nn.Linear)):
        net = QNetwork(noisy=noisy)
        assert net(obs).shape == (7, 5)
        layers = [net.presence, net.position, net.velocity, net.hidden, net.out]
        assert all(type(layer) is kind for layer in layers)
        assert [(layer.in_features, layer.out_features) for layer in layers] == [
            (5, 64), (10, 64), (10, 64), (192, 128), (128, 5)]
    with pytest.raises(ValueError, match=r"\(B, 5, 5\)"):
        QNetwork()(torch.rand(3, 25))


def test_each_branch_reads_its_own_columns():
    net = QNetwork(noisy=False)
    seen = {}
    for name in ("presence", "position", "velocity"):
        getattr(net, name).register_forward_hook(lambda m, inp, out, name=name: seen.__setitem__(name, inp[0]))
    obs = torch.arange(2 * 5 * 5, dtype=torch.float32).reshape(2, 5, 5)
    net(obs)
    # obs[b, row, col]: col 0 presence, cols 1-2 (x, y), cols 3-4 (vx, vy), row-major per vehicle
    assert torch.equal(seen["presence"], obs[:, :, 0])
    assert seen["position"][0].tolist() == [1, 2, 6, 7, 11, 12, 16, 17, 21, 22]
    assert seen["velocity"][0].tolist() == [3, 4, 8, 9, 13, 14, 18, 19, 23, 24]


def test_noisynet_acting_gives_each_agent_a_fresh_noise_sample(monkeypatch):
    calls = []
    real = madqn.reset_noise
    monkeypatch.setattr(madqn, "reset_noise", lambda m, g=None: calls.append(real(m, g)))
    net = QNetwork(noisy=True)
    before = net.out.weight_epsilon.clone()
    obs = np.zeros((4, 5, 5), dtype=np.float32)
    actions = madqn.act(net, obs, TrainConfig(), 0, None, torch.Generator().manual_seed(3))
    assert len(calls) == 4  # one sample ξ_i per agent (Alg. 1 line 6)
    assert not torch.equal(before, net.out.weight_epsilon)
    # oracle: the same generator, agent by agent: resample, then the greedy action of the noisy network
    g, expected = torch.Generator().manual_seed(3), []
    for i in range(4):
        real(net, g)
        expected.append(int(net(torch.as_tensor(obs[i : i + 1])).argmax()))
    assert actions.tolist() == expected
    # with noise, identical observations get different greedy actions across draws
    gen = torch.Generator().manual_seed(1)
    seen = {int(a) for _ in range(20) for a in madqn.act(net, obs, TrainConfig(), 0, None, gen)}
    assert len(seen) > 1


def test_madqn_epsilon_reaches_its_floor_on_schedule():
    cfg = TrainConfig(algo="madqn", eps_start=1.0, eps_end=0.05, eps_decay_episodes=100)
    assert epsilon(cfg, 0) == 1.0
    assert epsilon(cfg, 50) == pytest.approx(1.0 - 0.5 * 0.95)
    assert epsilon(cfg, 100) == pytest.approx(0.05) and epsilon(cfg, 180) == pytest.approx(0.05)
    # at the floor, about 5% of agent decisions are random: measure it against the greedy action
    net = QNetwork(noisy=False)
    obs = np.random.default_rng(0).random((4, 5, 5)).astype(np.float32)
    greedy = net(torch.as_tensor(obs)).argmax(1).numpy()
    rng = np.random.default_rng(0)
    differ = np.mean([madqn.act(net, obs, cfg, 150, rng, None) != greedy for _ in range(3000)])
    assert differ == pytest.approx(0.05 * 4 / 5, abs=0.01)  # a random action equals the greedy one 1 time in 5


def test_td_target_by_hand():
    target = QNetwork(noisy=False)
    with torch.no_grad():
        for p in target.parameters():
            p.zero_()
        target.out.bias.copy_(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]))  # Q(s', .) = (1..5) for every s'
    reward = torch.tensor([1.0, 2.0, -3.0])
    terminated = torch.tensor([0.0, 1.0, 0.0])
    y = td_target(target, reward, torch.rand(3, 5, 5), terminated, gamma=0.9)
    # y = r + γ max Q = 1 + 0.9 * 5;  terminal: y = r = 2;  -3 + 0.9 * 5
    assert y.tolist() == pytest.approx([5.5, 2.0, 1.5])


def test_learn_minimises_the_squared_td_error():
    torch.manual_seed(0)
    cfg = TrainConfig(algo="madqn", reward_scale=1.0, gamma=0.5, lr=1e-2)
    q_net, target = QNetwork(noisy=False), QNetwork(noisy=False)
    target.load_state_dict(q_net.state_dict())
    batch = Batch(torch.rand(8, 5, 5), torch.randint(0, 5, (8,)), torch.rand(8), torch.rand(8, 5, 5), torch.zeros(8))
    y = batch.reward + 0.5 * target(batch.next_obs).max(1).values
    q = q_net(batch.obs)[torch.arange(8), batch.action]
    expected = ((y - q) ** 2).mean().item()
    opt = torch.optim.Adam(q_net.parameters(), lr=1e-2)
    loss = madqn.learn(q_net, target, opt, batch, cfg, None)
    assert loss == pytest.approx(expected, rel=1e-5)
    for _ in range(50):
        last = madqn.learn(q_net, target, opt, batch, cfg, None)
    assert last < 0.1 * loss


def test_target_copied_every_n_steps(monkeypatch):
    copies = []
    real = QNetwork.load_state_dict
    monkeypatch.setattr(QNetwork, "load_state_dict", lambda self, sd, *a, **k: (copies.append(1), real(self, sd))[1])
    result = train(TrainConfig(**{**TINY, "eval_every": 0}), progress=False)
    steps = sum(r["steps"] for r in result["episodes"])
    assert copies and len(copies) == 1 + steps // 7  # the initial copy, then one every N⁻ = 7 steps


def test_same_seed_same_log_other_seed_differs():
    a = train(TrainConfig(**TINY), progress=False)["episodes"]
    b = train(TrainConfig(**TINY), progress=False)["episodes"]
    c = train(TrainConfig(**{**TINY, "seed": 1}), progress=False)["episodes"]
    strip = lambda log: [{k: v for k, v in r.items() if k != "wall_s"} for r in log]  # noqa: E731
    assert strip(a) == strip(b)
    assert strip(a) != strip(c)


@pytest.mark.parametrize("algo", ["noisynet", "madqn"])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, monkeypatch, algo):
    cfg = TrainConfig(**{**TINY, "algo": algo})
    train(cfg, tmp_path / "whole", progress=False)
    # crash in the middle of episode 4, after the checkpoint at episode 2 and the CSV rows of episode 3
    real_step, calls = madqn.make_env("low").__class__.step, []
    log = tmp_path / "cut" / "episodes.csv"

    def flaky_step(self, action):
        if log.exists() and len(rows(log)) == 3:
            calls.append(1)
            if len(calls) == 2:  # the second step of episode 4
                raise KeyboardInterrupt
        return real_step(self, action)

    monkeypatch.setattr(madqn.make_env("low").__class__, "step", flaky_step)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "cut", progress=False)
    monkeypatch.setattr(madqn.make_env("low").__class__, "step", real_step)
    assert len(rows(tmp_path / "cut" / "episodes.csv")) == 3  # logged as it went
    train(cfg, tmp_path / "cut", progress=False)  # the same command again resumes
    for name in ("episodes.csv", "evals.csv"):
        assert rows(tmp_path / "cut" / name) == rows(tmp_path / "whole" / name)
    assert len(rows(tmp_path / "whole" / "episodes.csv")) == 4 and len(rows(tmp_path / "whole" / "evals.csv")) == 2


def test_corrupt_or_mismatching_checkpoint_is_refused(tmp_path):
    train(TrainConfig(**{**TINY, "episodes": 2}), tmp_path, progress=False)
    with pytest.raises(CheckpointError, match="different run.*lr"):
        train(TrainConfig(**{**TINY, "lr": 1e-2}), tmp_path, progress=False)
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        train(TrainConfig(**TINY), tmp_path, progress=False)


@pytest.mark.parametrize("bad, match", [
    ({"algo": "ppo"}, "algo must be one of"), ({"episodes": 0}, "episodes must be > 0"),
    ({"batch_size": 200, "buffer_capacity": 100}, "must not exceed buffer_capacity"),
    ({"density": "rush"}, "density must be one of"), ({"eval_seeds": (1_000_000,)}, "overlap")])
def test_bad_config_rejected(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**bad)


def test_unknown_config_key_names_valid_keys():
    with pytest.raises(KeyError, match="learning_rate.*valid keys.*lr"):
        TrainConfig.from_dict({"learning_rate": 1e-3})


def test_cli_train_then_evaluate(tmp_path, capsys):
    from platoon.__main__ import main

    out = tmp_path / "run"
    assert main(["train", "--algo", "madqn", "--episodes", "2", "--out", str(out), "--set", "warmup_steps=5",
                 "batch_size=8", 'env_config={"duration": 5}', "eval_every=1", "eval_seeds=[100]"]) == 0
    header = (out / "episodes.csv").read_text().splitlines()[0].split(",")
    assert header == madqn.EPISODE_FIELDS and len(rows(out / "evals.csv")) == 2
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(out / "checkpoint.pt"), "--density", "low", "--seeds", "100-101",
                 "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(metrics) >= {"mean_return", "collision_rate", "overtake_rate", "mean_overtakes", "cohesion",
                            "mean_speed"} and metrics["episodes"] == 2
    assert main(["evaluate", "--policy", "scripted", "--seeds", "100", "--json"]) == 0
    scripted = json.loads(capsys.readouterr().out)
    assert scripted["collision_rate"] == 0.0 and scripted["mean_speed"] > 25


def test_evaluate_random_policy_crashes_more_than_scripted():
    rand = madqn.evaluate(madqn.random_policy(0), "low", range(100, 104))
    scripted = madqn.evaluate(madqn.scripted_policy, "low", range(100, 104))
    assert rand["collision_rate"] > scripted["collision_rate"]
    assert rand["mean_return"] < scripted["mean_return"]


def test_cli_set_parses_values_and_rejects_bad_items(tmp_path, capsys):
    from platoon.__main__ import main

    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--set", "lr"])
    assert "KEY=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--set", "learning_rate=0.1"])
    assert "valid keys" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--set", "optimizer=sgd"])
    assert "'adam' or 'rmsprop'" in capsys.readouterr().err
