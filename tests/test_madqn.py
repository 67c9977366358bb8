"""Step 5: the Q-network, Alg. 1's pieces checked by hand, and the training loop's run/stop/resume behaviour."""
import dataclasses
import csv
import json
import os
from dataclasses import asdict

import numpy as np
import pytest
import torch
from torch import nn

from platoon import dqfd, evaluation, madqn, runs, scenes, scripted, settings, vehicles
from platoon.madqn import QNetwork, TrainConfig, epsilon, td_target, train
from platoon.noisy import NoisyLinear, reset_noise
from platoon.replay import Batch
from platoon.runs import CheckpointError

TINY = dict(demo_episodes=20, demo_pretrain_steps=2,
            episodes=4, warmup_steps=20, batch_size=16, buffer_capacity=1_000, target_period=7, eval_every=2,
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


def _np_noisy_forward(net, obs, noise):
    """Oracle: the Fig. 3 network in numpy, with explicit noisy weights W = μ + σ ⊙ outer(f(ε_out), f(ε_in))."""
    f = lambda e: np.sign(e) * np.sqrt(np.abs(e))  # noqa: E731
    relu = lambda v: np.maximum(v, 0.0)  # noqa: E731

    def layer(module, x, eps_in, eps_out):
        w = module.weight_mu.detach().numpy() + module.weight_sigma.detach().numpy() * np.outer(f(eps_out), f(eps_in))
        b = module.bias_mu.detach().numpy() + module.bias_sigma.detach().numpy() * f(eps_out)
        return w @ x + b

    x = np.asarray(obs, dtype=np.float64)
    inputs = {"presence": x[:, 0], "position": x[:, 1:3].reshape(-1), "velocity": x[:, 3:5].reshape(-1)}
    h = np.concatenate([relu(layer(getattr(net, k), v, *noise[k])) for k, v in inputs.items()])
    h = relu(layer(net.hidden, h, *noise["hidden"]))
    return layer(net.out, h, *noise["out"])


def test_batched_acting_gives_each_agent_its_own_noisy_network():
    """Oracle: each agent's Q-values from its own explicit noisy weight matrices, built in numpy."""
    torch.manual_seed(0)
    net = QNetwork(noisy=True)
    obs = np.random.default_rng(0).random((4, 5, 5)).astype(np.float32)
    buffers = [b.clone() for b in net.buffers()]
    q = net(torch.as_tensor(obs), noise_per_row=torch.Generator().manual_seed(3)).detach().numpy()
    assert all(torch.equal(a, b) for a, b in zip(buffers, net.buffers()))  # the ε buffers are left alone
    # forward_per_row draws, layer by layer in forward order, ε_in = randn(B, p) then ε_out = randn(B, q)
    g, draws = torch.Generator().manual_seed(3), {}
    for name in ("presence", "position", "velocity", "hidden", "out"):
        layer = getattr(net, name)
        draws[name] = (torch.randn(4, layer.in_features, generator=g).numpy().astype(np.float64),
                       torch.randn(4, layer.out_features, generator=g).numpy().astype(np.float64))
    for i in range(4):
        mine = {k: (e_in[i], e_out[i]) for k, (e_in, e_out) in draws.items()}
        np.testing.assert_allclose(q[i], _np_noisy_forward(net, obs[i], mine), rtol=1e-4, atol=1e-5)
    actions = madqn.act(net, obs, TrainConfig(), 0, None, torch.Generator().manual_seed(3))
    assert actions.tolist() == q.argmax(axis=1).tolist()


def test_each_agents_noise_is_independent_and_distributed_as_the_loop():
    """Same observation for 4 agents: batched Q-values are uncorrelated across agents and distributed as the
    loop's (one reset_noise + forward per agent), by a two-sample Kolmogorov-Smirnov test."""
    from scipy.stats import ks_2samp

    torch.manual_seed(1)
    net = QNetwork(noisy=True)
    obs = torch.as_tensor(np.random.default_rng(1).random((1, 5, 5)).astype(np.float32)).expand(4, 5, 5)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        batched = np.stack([net(obs, noise_per_row=g)[:, 0].numpy() for _ in range(800)])  # (800, 4 agents)
        looped = []
        for _ in range(800):
            reset_noise(net, g)
            looped.append(net(obs[:1])[0, 0].item())
    corr = np.corrcoef(batched.T)[np.triu_indices(4, 1)]
    assert np.abs(corr).max() < 0.15, corr  # independent draws: no correlation between agents
    assert batched.std(axis=0).min() > 0.01  # and real noise
    for agent in range(4):
        assert ks_2samp(batched[:, agent], looped).pvalue > 1e-3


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


def test_learn_resamples_online_then_target_noise_and_scales_the_reward():
    """Oracle: Eq. 8 by hand, with the online and then the target network resampled from the same generator
    (Alg. 1 lines 11-12) and the reward multiplied by reward_scale."""
    torch.manual_seed(0)
    cfg = TrainConfig(gamma=0.9)  # NoisyNet, reward_scale 0.01
    q_net, target = QNetwork(noisy=True), QNetwork(noisy=True)
    madqn.update_target(q_net, target)
    g = torch.Generator().manual_seed(0)
    batch = Batch(torch.rand(8, 5, 5), torch.randint(0, 5, (8,)), 100 * torch.rand(8), torch.rand(8, 5, 5),
                  torch.tensor([0.0, 1.0] * 4))
    stale = [b.clone() for b in target.buffers()]
    by_hand = torch.Generator().manual_seed(5)
    reset_noise(q_net, by_hand)
    reset_noise(target, by_hand)
    with torch.no_grad():
        y = batch.reward * 0.01 + 0.9 * (1 - batch.terminated) * target(batch.next_obs).max(1).values
        expected = ((y - q_net(batch.obs)[torch.arange(8), batch.action]) ** 2).mean().item()
        for b, old in zip(target.buffers(), stale):  # put the stale noise back
            b.copy_(old)
    opt = torch.optim.SGD(q_net.parameters(), lr=0.0)
    g = torch.Generator().manual_seed(5)
    assert madqn.learn(q_net, target, opt, batch, cfg, g) == pytest.approx(expected, rel=1e-5)


def test_learn_clips_the_gradient_norm():
    """Oracle: plain SGD with lr 1 moves the parameters by exactly the clipped gradient, of norm grad_clip."""
    torch.manual_seed(0)
    cfg = TrainConfig(algo="madqn", reward_scale=1.0, grad_clip=0.5)
    q_net, target = QNetwork(noisy=False), QNetwork(noisy=False)
    batch = Batch(torch.rand(8, 5, 5), torch.randint(0, 5, (8,)), 1e3 * torch.ones(8), torch.rand(8, 5, 5),
                  torch.zeros(8))
    before = torch.cat([p.detach().flatten().clone() for p in q_net.parameters()])
    madqn.learn(q_net, target, torch.optim.SGD(q_net.parameters(), lr=1.0), batch, cfg, None)
    step = torch.cat([p.detach().flatten() for p in q_net.parameters()]) - before
    assert step.norm().item() == pytest.approx(0.5, rel=1e-4)  # the raw gradient norm is in the thousands


def test_update_target_copies_online_into_target():
    """ζ⁻ <- ζ: afterwards the target holds the online parameters, and the online network is unchanged."""
    q_net, target = QNetwork(noisy=True), QNetwork(noisy=True)
    online = {k: v.clone() for k, v in q_net.state_dict().items()}
    assert not torch.equal(q_net.hidden.weight_mu, target.hidden.weight_mu)
    madqn.update_target(q_net, target)
    for name, value in target.named_parameters():
        assert torch.equal(value, online[name]) and torch.equal(q_net.get_parameter(name), online[name])


@pytest.mark.parametrize("demos", [0, 20])
def test_target_copied_from_the_online_network_every_n_steps(monkeypatch, demos):
    """A spy on update_target: called once at the start and every N⁻ = 7 env steps, always online -> target; with
    demonstrations, also every 7 of the 15 pre-training steps (2) and once when pre-training ends."""
    copies = []
    real = madqn.update_target
    monkeypatch.setattr(madqn, "update_target", lambda q, t: (copies.append((q, t)), real(q, t)))
    cfg = TrainConfig(**{**TINY, "eval_every": 0, "demo_episodes": demos, "demo_pretrain_steps": 15})
    result = train(cfg, progress=False)
    steps = sum(r["steps"] for r in result["episodes"])
    assert len(copies) == 1 + (2 + 1 if demos else 0) + steps // 7
    assert all(q is result["q_net"] and t is not q for q, t in copies)


def checkpoint_of(tmp_path, **overrides):
    config = TrainConfig(**{**TINY, "eval_every": 0, **overrides})
    result = train(config, tmp_path, progress=False)
    return config, result, runs.load_checkpoint(tmp_path / "checkpoint.pt"), rows(tmp_path / "episodes.csv")


def test_replay_holds_crashes_as_terminal_and_time_limits_as_not(tmp_path):
    """Oracle: episodes.csv (steps, crashed): only the 4 transitions of a crash step are terminal; the stored
    rewards are the env's unscaled local rewards, whose mean over agents sums to the logged return."""
    config, _, state, log = checkpoint_of(tmp_path, algo="madqn", episodes=8, env_config={"duration": 12},
                                          warmup_steps=10_000)
    crashed = [int(r["crashed"]) for r in log]
    assert 0 < sum(crashed) < len(log)  # both endings occur in this run
    replay, start = state["replay"], 0
    for r in log:
        n = 4 * int(r["steps"])
        terminal = replay["terminated"][start : start + n]
        assert terminal[:-4].sum() == 0
        assert terminal[-4:].tolist() == [bool(int(r["crashed"]))] * 4
        rewards = replay["reward"][start : start + n].reshape(-1, 4)
        assert rewards.mean(axis=1).sum() == pytest.approx(float(r["return"]), rel=1e-4, abs=1e-3)
        start += n
    assert start == replay["size"]


def test_warm_up_then_one_gradient_step_per_env_step_with_adam(tmp_path):
    """Oracle: episodes.csv's step count minus warmup_steps; Adam's own state for the learning rate."""
    config, _, state, log = checkpoint_of(tmp_path, lr=3e-4)
    steps = sum(int(r["steps"]) for r in log)
    assert state["counters"]["gradient_steps"] == steps - config.warmup_steps > 0
    assert state["optimizer"]["param_groups"][0]["lr"] == 3e-4
    assert set(state["optimizer"]["param_groups"][0]) >= set(torch.optim.Adam(QNetwork().parameters(), lr=1).defaults)
    assert state["replay"]["capacity"] == config.buffer_capacity


def test_training_episodes_use_their_own_env_seeds(monkeypatch):
    """Episode e of training seed s runs on env seed 1e6 + 1e4 s + e (by hand); the evaluations on eval_seeds; the
    20 demonstration episodes, played first, on 1e6 + 1e4 s + 5000 + k."""
    seen = []
    cls = madqn.make_env("low").__class__
    real = cls.reset
    monkeypatch.setattr(cls, "reset",
                        lambda self, seed=None, options=None: (seen.append(seed), real(self, seed=seed))[1])
    train(TrainConfig(**{**TINY, "seed": 3, "eval_every": 2}), progress=False)
    seen = [s for s in seen if s is not None]  # highway-env's constructor resets once without a seed
    assert seen == [*range(1_035_000, 1_035_020), 1_030_000, 1_030_001, 100, 1_030_002, 1_030_003, 100]


def test_network_is_built_from_the_config_sigma0():
    """σ_w = σ0/√p at initialisation (Fortunato §3.2), with the config's σ0, before any learning."""
    result = train(TrainConfig(**{**TINY, "sigma0": 0.3, "warmup_steps": 10_000, "eval_every": 0,
                                  "demo_pretrain_steps": 0}), progress=False)
    net = result["q_net"]
    assert torch.allclose(net.presence.weight_sigma, torch.full((64, 5), 0.3 / 5**0.5))
    assert torch.allclose(net.hidden.bias_sigma, torch.full((128,), 0.3 / 192**0.5))


def test_greedy_policy_uses_the_mean_network():
    """Oracle: the numpy network with zero noise (W = μ); the net is left in training mode."""
    torch.manual_seed(0)
    net = QNetwork(noisy=True)
    obs = np.random.default_rng(0).random((4, 5, 5)).astype(np.float32)
    zero = {n: (np.zeros(getattr(net, n).in_features), np.zeros(getattr(net, n).out_features))
            for n in ("presence", "position", "velocity", "hidden", "out")}
    expected = [int(np.argmax(_np_noisy_forward(net, o, zero))) for o in obs]
    assert evaluation.greedy_policy(net)(None, obs).tolist() == expected and net.training


def test_same_seed_same_log_other_seed_differs():
    a = train(TrainConfig(**TINY), progress=False)["episodes"]
    b = train(TrainConfig(**TINY), progress=False)["episodes"]
    c = train(TrainConfig(**{**TINY, "seed": 1}), progress=False)["episodes"]
    strip = lambda log: [{k: v for k, v in r.items() if k != "wall_s"} for r in log]  # noqa: E731
    assert strip(a) == strip(b)
    assert strip(a) != strip(c)


@pytest.mark.parametrize("algo, extra", [("noisynet", {}), ("madqn", {}),
                                         ("noisynet", {"demo_episodes": 1, "demo_pretrain_steps": 5})])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, monkeypatch, algo, extra):
    cfg = TrainConfig(**{**TINY, "algo": algo, **extra})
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


def snapshot(folder):
    return {f.name: f.read_bytes() for f in sorted(folder.iterdir())}


def test_corrupt_missing_or_mismatching_checkpoint_is_refused_and_changes_nothing(tmp_path):
    """A refused resume leaves every file of the folder byte for byte as it was (config.json included)."""
    train(TrainConfig(**{**TINY, "episodes": 2}), tmp_path, progress=False)
    before = snapshot(tmp_path)
    with pytest.raises(CheckpointError, match="different run.*lr"):
        train(TrainConfig(**{**TINY, "lr": 1e-2}), tmp_path, progress=False)
    assert snapshot(tmp_path) == before
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    before = snapshot(tmp_path)
    with pytest.raises(CheckpointError, match="not a platoon checkpoint"):
        train(TrainConfig(**TINY), tmp_path, progress=False)
    assert snapshot(tmp_path) == before
    with pytest.raises(CheckpointError, match="no such file"):
        runs.load_checkpoint(tmp_path / "nothing.pt")


def one_line_error(capsys, argv):
    from platoon.__main__ import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_cli_errors_are_one_line_and_a_refused_resume_writes_nothing(tmp_path, capsys):
    from platoon.__main__ import main

    out = tmp_path / "run"
    tiny = ["--episodes", "1", "--out", str(out), "--set", "warmup_steps=5", "batch_size=8", "eval_every=0",
            'env_config={"duration": 3}']
    assert main(["train", *tiny]) == 0
    before = snapshot(out)
    err = one_line_error(capsys, ["train", *tiny, "lr=0.1"])
    assert "different run" in err and "lr" in err and "--out" in err
    assert snapshot(out) == before
    assert "no such file" in one_line_error(capsys, ["evaluate", "--checkpoint", str(tmp_path / "none.pt")])
    (tmp_path / "bad.pt").write_bytes(b"junk")
    assert "not a platoon checkpoint" in one_line_error(capsys, ["evaluate", "--checkpoint", str(tmp_path / "bad.pt")])
    assert "valid keys" in one_line_error(capsys, ["train", "--out", str(tmp_path / "x"), "--set", "learning_rate=1"])
    assert "invalid choice" in one_line_error(capsys, ["train", "--out", str(tmp_path / "x"), "--density", "rush"])
    assert "valid keys" in one_line_error(capsys, ["train", "--out", str(tmp_path / "x"), "--set",
                                                   'env_config={"densty": "low"}'])
    assert "valid keys here" in one_line_error(capsys, ["evaluate", "--policy", "random", "--set", "lr=1"])
    assert not (tmp_path / "x").exists()


def test_evaluate_defaults_to_the_checkpoints_density_and_env_config(tmp_path, capsys):
    """Oracle: evaluation.evaluate called directly with the checkpoint's own density and env_config."""
    from platoon.__main__ import main

    out = tmp_path / "run"
    cfg = TrainConfig(**{**TINY, "density": "high", "episodes": 1, "eval_every": 0, "env_config": {"duration": 4}})
    result = train(cfg, out, progress=False)
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(out / "checkpoint.pt"), "--seeds", "100-101", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert same(got, evaluation.evaluate(evaluation.greedy_policy(result["q_net"]), "high", [100, 101],
                                         {"duration": 4}))
    assert main(["evaluate", "--checkpoint", str(out / "checkpoint.pt"), "--seeds", "100", "--json", "--set",
                 'env_config={"duration": 2}']) == 0
    assert same(json.loads(capsys.readouterr().out), evaluation.evaluate(
        evaluation.greedy_policy(result["q_net"]), "high", [100], {"duration": 2}))


def test_evaluate_reference_policies_take_an_env_config(capsys):
    """Oracle: the scripted platoon evaluated directly in the changed scene (3-step episodes, high density), on
    top of the default scene (DEFAULT_ENV_CONFIG), not make_env's paper scene."""
    from platoon.__main__ import main

    assert main(["evaluate", "--policy", "scripted", "--density", "high", "--seeds", "100", "--json", "--set",
                 'env_config={"duration": 3}']) == 0
    got = json.loads(capsys.readouterr().out)
    assert same(got, evaluation.evaluate(scripted.scripted_policy, "high", [100],
                                         {**scenes.DEFAULT_ENV_CONFIG, "duration": 3}))
    assert not same(got, evaluation.evaluate(scripted.scripted_policy, "high", [100], {"duration": 3}))
    # make_env's own scene: the paper's
    assert not same(got, evaluation.evaluate(scripted.scripted_policy, "high", [100], {}))
    # no env_config: the default scene
    assert same(evaluation.evaluate(scripted.scripted_policy, "high", [100]),
                evaluation.evaluate(scripted.scripted_policy, "high", [100], scenes.DEFAULT_ENV_CONFIG))
    assert not same(evaluation.evaluate(scripted.scripted_policy, "high", [100]),
                    evaluation.evaluate(scripted.scripted_policy, "high", [100], {}))


def test_episode_log_has_one_reward_column_per_agent(tmp_path):
    """A 3-AV platoon logs r_av0..r_av2, each the agent's mean local reward per step."""
    result = train(TrainConfig(**{**TINY, "episodes": 1, "eval_every": 0,
                                  "env_config": {"duration": 4, "controlled_vehicles": 3}}), tmp_path, progress=False)
    header = (tmp_path / "episodes.csv").read_text().splitlines()[0].split(",")
    assert [h for h in header if h.startswith("r_av")] == ["r_av0", "r_av1", "r_av2"]
    assert set(result["episodes"][0]) == set(header)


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
    assert header == runs.episode_fields(4) and len(rows(out / "evals.csv")) == 2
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
    rand = evaluation.evaluate(evaluation.random_policy(0), "low", range(100, 104), scenes.PAPER_ENV_CONFIG)
    by_hand = evaluation.evaluate(scripted.scripted_policy, "low", range(100, 104), scenes.PAPER_ENV_CONFIG)
    assert rand["collision_rate"] > by_hand["collision_rate"]
    assert rand["mean_return"] < by_hand["mean_return"]


def test_cli_set_parses_values_and_rejects_bad_items(tmp_path, capsys):
    from platoon.__main__ import main

    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--set", "lr"])
    assert "KEY=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--set", "learning_rate=0.1"])
    assert "valid keys" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--set", "optimizer=sgd"])  # a field the code no longer has
    assert "valid keys" in capsys.readouterr().err


def test_paper_preset_spells_out_the_paper_literal_setting(tmp_path, capsys):
    """By hand: the paper's scene (HDV target speeds 20-25 m/s), the literal r_h, no AV safety layer, 200 episodes;
    options and --set go on top, an env_config merging into the preset's."""
    from platoon.__main__ import main

    assert settings.PRESETS["paper"] == {"episodes": 200, "demo_episodes": 0, "env_config": {
        "hdv_target_speed": [20.0, 25.0], "av_gap_keeping": False, "reward": {"penalty_only": False}},
        "sigma0": 0.05, "eps_end": 0.1, "eps_decay_episodes": 100,  # the exploration its screen chose
        "store_proposed": False, "veto_penalty": 0.0, "gap_keeping_penalty": 0.0, "unshielded_episodes": 0}
    out = tmp_path / "run"
    assert main(["train", "--preset", "paper", "--episodes", "1", "--out", str(out), "--set", "eval_every=0",
                 'env_config={"duration": 3}']) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["episodes"] == 1 and config["env_config"] == {
        "hdv_target_speed": [20.0, 25.0], "av_gap_keeping": False, "reward": {"penalty_only": False}, "duration": 3}
    capsys.readouterr()
    assert main(["evaluate", "--policy", "scripted", "--preset", "paper", "--seeds", "100", "--json", "--set",
                 'env_config={"duration": 3}']) == 0
    assert same(json.loads(capsys.readouterr().out), evaluation.evaluate(
        scripted.scripted_policy, "low", [100], {**settings.PRESETS["paper"]["env_config"], "duration": 3}))
    assert "--preset is for --policy" in one_line_error(capsys, ["evaluate", "--checkpoint",
                                                                 str(out / "checkpoint.pt"), "--preset", "paper"])


def test_evaluate_headway_violations_is_the_share_of_av_steps_below_t_h():
    """Oracle: the same episodes stepped here, counting AV-steps whose gap to the vehicle ahead (info's d_headway)
    is below t_h v (info's speeds), over steps x AVs, averaged over episodes."""
    from platoon.env import make_env

    env_config = {"duration": 8, "hdv_target_speed": [15.0, 20.0]}
    env, shares = make_env("high", **env_config), []
    for seed in (100, 101):
        obs, info = env.reset(seed=seed)
        below = steps = 0
        while True:
            obs, _, terminated, truncated, info = env.step(scripted.scripted_policy(env, obs))
            below, steps = below + int((info["d_headway"] < 1.2 * info["speeds"]).sum()), steps + 1
            if terminated or truncated:
                break
        shares.append(below / (steps * 4))
    got = evaluation.evaluate(scripted.scripted_policy, "high", [100, 101], env_config)["headway_violations"]
    assert got == pytest.approx(np.mean(shares)) and 0 < got < 1


def same(a: dict, b: dict) -> bool:
    """Dict equality in which nan equals nan (an own-lane overtake rate with no own-lane HDV is nan)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_constant_policy_gives_every_agent_the_same_action_and_rejects_bad_ones():
    obs = np.zeros((4, 5, 5), dtype=np.float32)
    assert evaluation.constant_policy("FASTER")(None, obs).tolist() == [3, 3, 3, 3]
    assert evaluation.constant_policy(0)(None, obs[:3]).tolist() == [0, 0, 0]
    for bad in ("FAST", 5, -1, 1.0):
        with pytest.raises(ValueError, match="unknown action .* valid: LANE_LEFT, IDLE"):
            evaluation.constant_policy(bad)
    assert evaluation.REFERENCE_POLICIES[2:-1] == tuple(f"constant:{a}" for a in madqn.ACTIONS)
    with pytest.raises(ValueError, match="unknown reference policy 'constant:UP'; valid: scripted, random"):
        evaluation.reference_policy("constant:UP")


def test_two_phase_plan_changes_to_the_left_lane_once_then_presses_faster():
    """Oracle: the same episode stepped by hand with highway-env's own action indices, and the AVs' target lanes."""
    from highway_env.envs.common.action import DiscreteMetaAction

    index = {name: k for k, name in DiscreteMetaAction.ACTIONS_ALL.items()}
    left, faster = index["LANE_LEFT"], index["FASTER"]
    scene = {"hdv_target_speed": [15.0, 20.0]}
    (row,) = evaluation.play(evaluation.reference_policy("two-phase"), "low", [200], scene)
    env = madqn.make_env("low", **scene)
    obs, _ = env.reset(seed=200)
    by_hand, step = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.full(len(obs), left if step == 0 else faster))
        if step == 0:  # every AV heads for the left lane (lane 0) and keeps it
            assert [av.target_lane_index[2] for av in env.unwrapped.controlled_vehicles] == [0] * len(obs)
        by_hand, step = by_hand + reward, step + 1
        if terminated or truncated:
            break
    assert (row["return"], row["steps"]) == (by_hand, step) and step > 1
    assert [av.lane_index[2] for av in env.unwrapped.controlled_vehicles] == [0] * len(obs)


def test_untrained_network_is_the_one_train_starts_from():
    """Oracle: train() with no gradient step (no pre-training, warm-up longer than the run) returns its initial
    network. Another seed gives another network; torch's global generator is left alone."""
    for algo in madqn.ALGOS:
        cfg = TrainConfig(**{**TINY, "algo": algo, "episodes": 1, "warmup_steps": 10_000, "eval_every": 0, "seed": 3,
                             "demo_pretrain_steps": 0})
        trained = dict(train(cfg, progress=False)["q_net"].named_parameters())
        torch.manual_seed(123)
        before = torch.get_rng_state()
        untrained = dict(madqn.untrained_network(cfg).named_parameters())
        assert torch.equal(torch.get_rng_state(), before)
        assert trained.keys() == untrained.keys()
        assert all(torch.equal(trained[k], untrained[k]) for k in trained), algo
        other = madqn.untrained_network(TrainConfig(**{**TINY, "algo": algo, "seed": 4}))
        assert not torch.equal(other.out.weight_mu if algo == "noisynet" else other.out.weight,
                               untrained["out.weight_mu" if algo == "noisynet" else "out.weight"])


def test_train_saves_the_network_dqfd_pre_training_gave(tmp_path):
    """Oracle: with a warm-up longer than the run, no gradient step follows pre-training, so the network train()
    returns is the pre-trained one: pretrained.pt must equal it, and differ from the untrained network. With
    gradient steps after it, it differs from the final network; without demonstrations there is no file."""
    cfg = TrainConfig(**{**TINY, "episodes": 1, "warmup_steps": 10_000, "eval_every": 0, "demo_pretrain_steps": 5})
    final = train(cfg, tmp_path / "a", progress=False)["q_net"].state_dict()
    pretrained = runs.load_checkpoint(tmp_path / "a" / "pretrained.pt")
    assert pretrained["config"] == asdict(cfg)
    assert all(torch.equal(final[k], pretrained["q_net"][k]) for k in final)
    untrained = madqn.untrained_network(cfg).state_dict()
    assert not all(torch.equal(untrained[k], pretrained["q_net"][k]) for k in untrained)
    learning = train(TrainConfig(**{**TINY, "demo_pretrain_steps": 5}), tmp_path / "b", progress=False)["q_net"]
    again = madqn.load_network(tmp_path / "b" / "pretrained.pt")[0].state_dict()
    assert not all(torch.equal(learning.state_dict()[k], again[k]) for k in again)
    train(TrainConfig(**{**TINY, "demo_episodes": 0, "episodes": 1}), tmp_path / "c", progress=False)
    assert not (tmp_path / "c" / "pretrained.pt").exists()


def test_summary_rates_by_hand():
    """Hand-made episodes: the passed-all rate counts an episode with nothing to pass as done; the own-lane rate is
    taken over the episodes that have an own-lane HDV (2 here, 1 of them passed in full), nan if none has."""
    def ep(to_pass, passed, own_to_pass, own_passed, ret=1.0, seed=0, crashed=False, vetoes=0, kept=0):
        return {"seed": seed, "return": ret, "crashed": crashed, "steps": 10, "hdvs_to_pass": to_pass,
                "overtakes": passed, "own_lane_to_pass": own_to_pass, "own_lane_overtakes": own_passed,
                "cohesion": 1.0, "mean_speed": 20.0, "headway_violations": 0.0, "vetoes": vetoes, "gap_keeping": kept}

    rows = [ep(2, 2, 1, 1, 4.0, 7, vetoes=3), ep(2, 1, 2, 1, 2.0, 5, True, kept=8), ep(1, 1, 0, 0, seed=6),
            ep(0, 0, 0, 0, seed=9)]
    m = evaluation.summarise_episodes(rows)
    assert m["overtake_rate"] == 0.75 and m["mean_overtakes"] == 1.0
    assert m["own_lane_overtake_rate"] == 0.5 and m["mean_own_lane_overtakes"] == 0.5
    # one value per episode, in the order played, beside the means
    assert (m["seeds"], m["returns"], m["collisions"], m["vetoes"], m["gap_keeping"]) == \
        ([7, 5, 6, 9], [4.0, 2.0, 1.0, 1.0], [0, 1, 0, 0], [3, 0, 0, 0], [0, 8, 0, 0])
    assert (m["mean_return"], m["collision_rate"], m["mean_vetoes"], m["mean_gap_keeping"]) == (2.0, 0.25, 0.75, 2.0)
    assert tuple(k for k in m if k not in ("episodes", *evaluation.EPISODE_FIELDS)) == evaluation.EVAL_METRICS
    assert np.isnan(evaluation.summarise_episodes(rows[2:])["own_lane_overtake_rate"])


def test_evaluate_constant_and_untrained_policies_from_the_command_line(capsys):
    """Oracle: evaluate() called directly on the same policies; bad names and seeds get one line."""
    from platoon.__main__ import main

    assert main(["evaluate", "--policy", "constant:FASTER", "--seeds", "100", "--json", "--set",
                 'env_config={"duration": 3}']) == 0
    got = json.loads(capsys.readouterr().out)
    scene = {**scenes.DEFAULT_ENV_CONFIG, "duration": 3}
    assert same(got, evaluation.evaluate(evaluation.constant_policy("FASTER"), "low", [100], scene))
    assert not same(got, evaluation.evaluate(evaluation.constant_policy("SLOWER"), "low", [100], scene))
    assert main(["evaluate", "--policy", "untrained", "--seed", "2", "--algo", "madqn", "--seeds", "100", "--json",
                 "--set", 'env_config={"duration": 3}']) == 0
    got = json.loads(capsys.readouterr().out)
    net = madqn.untrained_network(TrainConfig(algo="madqn", seed=2))
    assert same(got, evaluation.evaluate(evaluation.greedy_policy(net), "low", [100], scene))
    for argv, message in ((["--policy", "constant:FAST"], "unknown policy 'constant:FAST'; valid: scripted, random"),
                          (["--policy", "untrained"], "needs --seed"),
                          (["--policy", "untrained", "--seed", "-1"], "--seed must be a training seed >= 0"),
                          (["--policy", "scripted", "--seed", "1"], "--seed and --algo are for --policy untrained")):
        assert message in one_line_error(capsys, ["evaluate", *argv])


def test_q_diagnostics_by_hand():
    """A network whose Q-values are its output bias (1, 3, 2, 0, -1) in every state: the action gap is 3 - 2 = 1 for
    every agent; plain layers have no noise spread, noisy layers with σ = 0 none either, with σ > 0 some."""
    obs = np.random.default_rng(0).random((4, 5, 5)).astype(np.float32)
    generator = torch.Generator().manual_seed(0)
    plain = QNetwork(noisy=False)
    with torch.no_grad():
        plain.out.weight.zero_()
        plain.out.bias.copy_(torch.tensor([1.0, 3.0, 2.0, 0.0, -1.0]))
    gap, spread = evaluation.q_diagnostics(plain, obs, generator)
    assert gap.tolist() == [1.0] * 4 and spread.tolist() == [0.0] * 4
    noisy = QNetwork(noisy=True, sigma0=0.0)
    gap, spread = evaluation.q_diagnostics(noisy, obs, generator)
    q = noisy.eval()(torch.as_tensor(obs)).detach().numpy()
    noisy.train()
    top = np.sort(q, axis=1)
    np.testing.assert_allclose(gap, top[:, -1] - top[:, -2], rtol=1e-6)
    np.testing.assert_allclose(spread, 0.0, atol=1e-7)
    assert (evaluation.q_diagnostics(QNetwork(noisy=True, sigma0=0.5), obs, generator)[1] > 0).all()


def test_training_logs_the_diagnostics_without_changing_the_run(monkeypatch):
    """Oracle: the same run with q_diagnostics replaced by zeros gives the same log, gradient steps included: the
    diagnostics draw their noise from a generator of their own."""
    cfg = TrainConfig(**{**TINY, "eval_every": 0})
    logged = train(cfg, progress=False)["episodes"]
    assert all(r["action_gap"] > 0 and r["q_noise"] > 0 for r in logged)
    assert any(np.isfinite(r["mean_loss"]) for r in logged)  # learning happened
    monkeypatch.setattr(madqn, "q_diagnostics", lambda q_net, obs, g: (np.zeros(len(obs)), np.zeros(len(obs))))
    silent = train(cfg, progress=False)["episodes"]
    keep = lambda log: [{k: v for k, v in r.items() if k not in ("action_gap", "q_noise", "wall_s")} for r in log]  # noqa: E731
    assert json.dumps(keep(logged)) == json.dumps(keep(silent))


def test_env_config_must_be_a_mapping(tmp_path, capsys):
    with pytest.raises(ValueError, match="env_config must be a JSON object"):
        TrainConfig(env_config=[1, 2])
    assert "env_config must be a JSON object" in one_line_error(
        capsys, ["train", "--out", str(tmp_path / "run"), "--set", "env_config=[1,2]"])
    assert not (tmp_path / "run").exists()


def zero_network():
    """A plain Q-network whose every parameter is 0: Q = 0 everywhere."""
    net = QNetwork(noisy=False)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    return net


def terminal_batch():
    """Two terminal transitions with rewards 3 and 0.5, actions 0 and 1."""
    return Batch(torch.rand(2, 5, 5), torch.tensor([0, 1]), torch.tensor([3.0, 0.5]), torch.rand(2, 5, 5),
                 torch.ones(2))


def test_learn_returns_eq_8s_squared_td_error_by_hand():
    """Zero networks, terminal transitions with rewards 3 and 0.5 (reward_scale 1): TD errors 3 and 0.5, so Eq. 8's
    squared loss is (9 + 0.25) / 2 = 4.625."""
    q_net = zero_network()
    cfg = TrainConfig(algo="madqn", reward_scale=1.0)
    got = madqn.learn(q_net, zero_network(), torch.optim.SGD(q_net.parameters(), lr=0.0), terminal_batch(), cfg, None)
    assert got == pytest.approx(4.625)


def test_a_config_written_before_the_shield_taught_reads_as_teaching_nothing():
    """A config.json or checkpoint written before the shield's fields existed meant no teaching (they did not
    exist), whatever training's defaults are now; demonstrations absent meant none (DQfD came later)."""
    teaching = {"store_proposed": True, "veto_penalty": 10.0, "gap_keeping_penalty": 1.0, "unshielded_episodes": 5,
                "demo_episodes": 100}  # defaults that teach, as the safety screen may choose
    today = {**asdict(TrainConfig(**TINY)), **teaching}
    old = {k: v for k, v in today.items() if k not in teaching}
    read = TrainConfig.from_dict(settings.with_defaults(old, today))
    assert (read.store_proposed, read.veto_penalty, read.gap_keeping_penalty, read.unshielded_episodes,
            read.demo_episodes) == (False, 0.0, 0.0, 0, 0)
    assert settings.with_defaults(today, today) == today  # a config that has the fields keeps them


def test_configs_of_removed_variants_read_as_today_or_are_retired(tmp_path, capsys):
    """A saved config that sets a removed field (settings.REMOVED) to today's behaviour reads as today's config; one
    with another value is a retired variant: planned for reading, left out of training in one line, its network
    refused in one line; and the field is an unknown key for a new run."""
    from platoon import sweep

    today = asdict(TrainConfig(**TINY))
    assert TrainConfig.from_saved({**today, "dueling": False, "optimizer": "adam"}) == TrainConfig(**TINY)
    (cell,) = sweep.plan({"a": {"dueling": True, **TINY}}, [0], tmp_path)
    assert cell.retired == (("dueling", True),) and cell.config == TrainConfig(**{**TINY, "seed": 0})
    capsys.readouterr()
    assert sweep.sweep([cell], workers=1, progress=False) == []  # left out, in one line, not trained
    assert "leaving out 1 cell(s) of variants the code no longer has" in capsys.readouterr().out
    assert not (tmp_path / "a").exists()
    with pytest.raises(KeyError, match="unknown TrainConfig key"):
        TrainConfig.from_dict({"dueling": True})
    path = tmp_path / "network.pt"
    torch.save({"config": {**today, "dueling": True}, "q_net": {}}, path)
    with pytest.raises(CheckpointError, match="variant this code no longer builds"):
        madqn.load_network(path)
    assert "no longer builds" in one_line_error(capsys, ["evaluate", "--checkpoint", str(path)])


class Payload:
    """Unpickling it would call os.system("touch pwned"): what a crafted network.pt asks for."""

    def __reduce__(self):
        return os.system, ("touch pwned",)


def test_a_crafted_network_file_runs_no_code_and_gets_one_line(tmp_path, capsys, monkeypatch):
    """Loading a file whose pickle asks for os.system refuses before anything runs (the planted command would
    create a file), in one line naming what it asked for; so does a resume from such a checkpoint. A file that is
    no checkpoint at all is said to be one, and nobody is told to delete it."""
    monkeypatch.chdir(tmp_path)
    torch.save({"config": Payload(), "q_net": {}}, tmp_path / "network.pt")
    for argv in (["evaluate", "--checkpoint", "network.pt"], ["diagnose", "--checkpoint", "network.pt"]):
        err = one_line_error(capsys, argv)
        assert "refused" in err and "system" in err and not (tmp_path / "pwned").exists()
    (tmp_path / "run").mkdir()
    torch.save({"config": Payload(), "q_net": {}}, tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="refused"):
        train(TrainConfig(**TINY), tmp_path / "run", progress=False)
    assert not (tmp_path / "pwned").exists()
    (tmp_path / "passwd").write_text("root:x:0:0:root:/root:/bin/bash\n")
    err = one_line_error(capsys, ["evaluate", "--checkpoint", "passwd"])
    assert "not a platoon checkpoint" in err and "delete" not in err


def test_checkpoints_hold_no_numpy_objects_and_old_ones_still_load(tmp_path):
    """Oracle: torch's own weights-only check lists no unsafe global in a new checkpoint; a checkpoint written the
    old way (numpy arrays pickled as they are) loads with exactly the allowed numpy types."""
    _, _, state, _ = checkpoint_of(tmp_path / "new")
    assert torch.serialization.get_unsafe_globals_in_checkpoint(tmp_path / "new" / "checkpoint.pt") == []
    assert isinstance(state["replay"]["obs"], np.ndarray)
    old = tmp_path / "old.pt"
    torch.save({"config": state["config"], "q_net": state["q_net"], "replay": state["replay"]}, old)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(old)  # numpy's, pickled directly
    np.testing.assert_array_equal(runs.load_checkpoint(old)["replay"]["obs"], state["replay"]["obs"])


def test_margin_loss_by_hand():
    """DQfD's J_E with Q = (1, 2, 3, 0, 0) and margin 0.5: for a_E = 2 (already ahead by more than the margin)
    max(1.5, 2.5, 3, 0.5, 0.5) - 3 = 0; for a_E = 0, max(1, 2.5, 3.5, 0.5, 0.5) - 1 = 2.5."""
    q = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0]] * 2)
    assert dqfd.margin_loss(q, torch.tensor([2, 0]), 0.5).tolist() == pytest.approx([0.0, 2.5])


def test_learn_adds_the_margin_loss_on_demonstration_rows_only():
    """Every Q(s, ·) = (1, 2, 3, 0, 0); terminal rewards 3 and 0.5 for actions 0 and 2, reward_scale 1, margin
    0.05. Eq. 8: ((3 - 1)² + (0.5 - 3)²) / 2 = 5.125. J_E of row 0 (a_E = 0): max(1, 2.05, 3.05, 0.05, 0.05) - 1
    = 2.05; of row 1 (a_E = 2, ahead by more than the margin): 0. The mean of J_E is over the demonstration rows
    only: a J_E that reached row 0 when only row 1 is a demonstration would add 1.025."""
    batch = Batch(torch.rand(2, 5, 5), torch.tensor([0, 2]), torch.tensor([3.0, 0.5]), torch.rand(2, 5, 5),
                  torch.ones(2))
    cfg = TrainConfig(algo="madqn", reward_scale=1.0, demo_margin=0.05)
    for is_demo, expected in ((None, 5.125), (torch.tensor([False, False]), 5.125),
                              (torch.tensor([False, True]), 5.125), (torch.tensor([True, False]), 5.125 + 2.05),
                              (torch.tensor([True, True]), 5.125 + 1.025)):
        q_net = zero_network()
        with torch.no_grad():
            q_net.out.bias.copy_(torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0]))
        got = madqn.learn(q_net, zero_network(), torch.optim.SGD(q_net.parameters(), lr=0.0), batch, cfg, None,
                          is_demo)
        assert got == pytest.approx(expected), is_demo


def test_demonstrations_are_the_scripted_platoon_on_seeds_of_their_own():
    """Oracle: the scripted platoon replayed by hand on the first demonstration seed; the seeds are disjoint from
    the training and evaluation episodes'."""
    cfg = TrainConfig(**{**TINY, "demo_episodes": 2})
    demos = dqfd.demonstrations(cfg)
    assert len(demos) == 2 * 10 * 4  # 2 episodes of 10 steps, 4 agents (no crash)
    env = madqn.make_env("low", **cfg.env_config)
    obs, _ = env.reset(seed=evaluation.demo_seeds(cfg.seed, cfg.demo_episodes)[0])
    actions, observations = [], []
    for _ in range(10):
        observations.append(obs)
        actions.append(scripted.scripted_actions(env))
        obs, *_ = env.step(actions[-1])
    np.testing.assert_array_equal(demos.action[:40], np.concatenate(actions))
    np.testing.assert_array_equal(demos.obs[:40], np.concatenate(observations))
    assert (demos.action[:40] != demos.action[0]).any()  # not one constant action
    seeds = set(evaluation.demo_seeds(cfg.seed, cfg.demo_episodes))
    assert not seeds & set(evaluation.training_seeds(cfg.seed, cfg.episodes)) and not seeds & set(cfg.eval_seeds)
    with pytest.raises(ValueError, match="hold 40 transitions, fewer than batch_size 128"):
        dqfd.demonstrations(TrainConfig(**{**TINY, "demo_episodes": 1, "batch_size": 128}))
    for bad, match in (({"demo_fraction": 1.0}, "demo_fraction must be"), ({"demo_episodes": -1}, "demo_episodes"),
                       ({"demo_episodes": 1, "episodes": 6000}, "episodes must be <= 5000"),
                       ({"demo_margin": -0.1}, "demo_margin must be")):
        with pytest.raises(ValueError, match=match):
            TrainConfig(**bad)


def buffer_rows(demos) -> list[np.ndarray]:
    return [getattr(demos, k)[: len(demos)] for k in ("obs", "action", "reward", "next_obs", "terminated")]


def test_cached_demonstrations_equal_fresh_ones_and_a_changed_setting_misses(tmp_path, monkeypatch):
    """Oracle: the buffer filled without a cache. The second fill reads the file (the teacher is never asked:
    `dqfd.rollout` is made to fail), and any setting the demonstrations depend on (the density, the scene, the
    seeds, the teacher) writes a file of its own; one they do not depend on (the learner's algo) reads the same."""
    cfg = TrainConfig(**{**TINY, "demo_episodes": 2, "env_config": {"duration": 4}})
    fresh = buffer_rows(dqfd.demonstrations(cfg))
    first = buffer_rows(dqfd.demonstrations(cfg, tmp_path))
    assert len(list(tmp_path.glob("*.npz"))) == 1
    real = dqfd.rollout
    monkeypatch.setattr(dqfd, "rollout", lambda *a, **k: pytest.fail("the cache was not read"))
    again = buffer_rows(dqfd.demonstrations(dataclasses.replace(cfg, algo="madqn"), tmp_path))
    for a, b, c in zip(fresh, first, again):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    monkeypatch.setattr(dqfd, "rollout", real)
    for change in ({"density": "high"}, {"env_config": {"duration": 5}}, {"seed": 1}, {"demo_episodes": 3},
                   {"demo_teacher": "planner"}):
        before = len(list(tmp_path.glob("*.npz")))
        dqfd.demonstrations(dataclasses.replace(cfg, **change), tmp_path)
        assert len(list(tmp_path.glob("*.npz"))) == before + 1, change


def test_the_planner_teaches_its_own_actions(tmp_path):
    """Oracle: the planner replayed by hand on the first demonstration seed (2 decisions)."""
    from platoon.planner import PlannerBudget, plan

    cfg = TrainConfig(**{**TINY, "demo_episodes": 1, "batch_size": 8, "demo_teacher": "planner",
                         "env_config": {"duration": 2}})
    demos = dqfd.demonstrations(cfg)
    env = madqn.make_env("low", **cfg.env_config)
    env.reset(seed=evaluation.demo_seeds(cfg.seed, 1)[0])
    actions = []
    for _ in range(2):
        actions.append(plan(env, PlannerBudget()))
        env.step(actions[-1])
    np.testing.assert_array_equal(demos.action[:8], np.concatenate(actions))
    with pytest.raises(ValueError, match="demo_teacher must be scripted or planner, got 'oracle'"):
        TrainConfig(demo_teacher="oracle")


@pytest.mark.parametrize("content", [b"not a zip", None])
def test_a_crafted_demonstration_file_is_one_line_and_left_as_it_is(tmp_path, content):
    """A file that does not load, or one whose key is not its name's: one line naming it, the file kept."""
    cfg = TrainConfig(**{**TINY, "demo_episodes": 2, "env_config": {"duration": 4}})
    dqfd.demonstrations(cfg, tmp_path)
    path = next(tmp_path.glob("*.npz"))
    if content is None:  # another setting's demonstrations under this name
        dqfd.demonstrations(dataclasses.replace(cfg, seed=1), tmp_path / "other")
        content = next((tmp_path / "other").glob("*.npz")).read_bytes()
    path.write_bytes(content)
    with pytest.raises(dqfd.DemonstrationFileError) as err:
        dqfd.demonstrations(cfg, tmp_path)
    assert path.name in str(err.value) and "\n" not in str(err.value) and path.read_bytes() == content


def test_mixed_batch_takes_its_last_quarter_from_the_demonstrations():
    from platoon.replay import ReplayBuffer

    replay, demos = ReplayBuffer(100, (5, 5), seed=0), ReplayBuffer(100, (5, 5), seed=1)
    replay.push(np.zeros((50, 5, 5)), np.zeros(50, int), np.zeros(50), np.zeros((50, 5, 5)), np.zeros(50, bool))
    demos.push(np.ones((50, 5, 5)), np.ones(50, int), np.ones(50), np.ones((50, 5, 5)), np.zeros(50, bool))
    batch, is_demo = dqfd.mixed_batch(replay, demos, TrainConfig(batch_size=16, demo_fraction=0.25))
    assert is_demo.tolist() == [False] * 12 + [True] * 4
    assert (batch.obs.flatten(1).mean(1) == is_demo.float()).all() and (batch.action == is_demo.long()).all()


def test_pretraining_on_demonstrations_makes_the_network_act_like_the_scripted_platoon(tmp_path):
    """After 300 pre-training steps (no env step: warm-up never ends), the greedy network picks the scripted
    platoon's action on its demonstration states far more often than the untrained network it started from."""
    cfg = TrainConfig(**{**TINY, "episodes": 1, "warmup_steps": 10_000, "eval_every": 0, "demo_episodes": 3,
                         "demo_pretrain_steps": 300, "algo": "madqn", "env_config": {**scenes.DEFAULT_ENV_CONFIG,
                                                                                     "duration": 30}})
    demos = dqfd.demonstrations(cfg)
    obs, expert = torch.as_tensor(demos.obs[: len(demos)]), demos.action[: len(demos)]
    agree = lambda net: float((net(obs).argmax(1).numpy() == expert).mean())  # noqa: E731
    before, after = agree(madqn.untrained_network(cfg)), agree(train(cfg, progress=False)["q_net"])
    assert after > 0.8 and after > before + 0.3, (before, after)


def test_the_replay_stores_the_actions_the_env_executed(tmp_path):
    """Alg. 1 line 9 as written (the shield's `store_proposed` off): with the safety supervisor, random MADQN actions
    (ε = 1) include vetoed lane changes: replaying the stored actions on the same seed reproduces every stored next
    observation, and each stored action passes the supervisor unchanged (a vetoed LANE_LEFT stored as chosen would
    come back as IDLE)."""
    cfg = TrainConfig(**{**TINY, "episodes": 1, "algo": "madqn", "warmup_steps": 10_000, "eval_every": 0,
                         "store_proposed": False,
                         "env_config": {**scenes.DEFAULT_ENV_CONFIG, "duration": 40, "safety_supervisor": True}})
    train(cfg, tmp_path, progress=False)
    replay = runs.load_checkpoint(tmp_path / "checkpoint.pt")["replay"]
    env = madqn.make_env("low", **cfg.env_config)
    env.reset(seed=evaluation.training_seeds(cfg.seed, cfg.episodes)[0])
    steps = replay["size"] // 4
    for t in range(steps):
        stored = replay["action"][4 * t: 4 * t + 4]
        np.testing.assert_array_equal(vehicles.supervise(env, stored), stored)
        next_obs, *_ = env.step(stored)
        np.testing.assert_array_equal(next_obs, replay["next_obs"][4 * t: 4 * t + 4])
    assert steps > 5


def test_sigma0_zero_is_the_noise_free_control():
    """σ0 = 0: every σ is 0 at the start and still exactly 0 after training (a learned σ would move: its gradient
    is ε ⊙ ∂L/∂w), so the training-mode network is its mean network; with σ0 = 0.05 the same run moves σ."""
    config = TrainConfig(**{**TINY, "demo_episodes": 0, "eval_every": 0, "sigma0": 0.0})
    net = train(config, progress=False)["q_net"]
    sigmas = [p for name, p in net.named_parameters() if name.endswith("_sigma")]
    assert len(sigmas) == 10 and all(float(p.abs().max()) == 0.0 for p in sigmas)
    obs = torch.rand(6, 5, 5)
    reset_noise(net, torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(net.train()(obs), net.eval()(obs))
    noisy = train(dataclasses.replace(config, sigma0=0.05), progress=False)["q_net"]
    start = madqn.untrained_network(dataclasses.replace(config, sigma0=0.05))
    assert not torch.equal(noisy.hidden.weight_sigma, start.hidden.weight_sigma)
