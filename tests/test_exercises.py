"""The worked solutions of the notebooks' exercises (notebooks/solutions/stepNN.py), each checked against the
module it is about or an independent oracle: torch's nn.Linear, Monte Carlo estimates from the module itself,
counts of the random numbers actually drawn, the environment stepped on a placed scene, highway-env's own
KinematicObservation, PettingZoo's API test, the replay buffer's own arrays and step 5's td_target, margin_loss and
train (spied on). Every solution function is named in its notebook, and every notebook 01-05 points to its solution
file."""
import dataclasses
import importlib.util
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = ROOT / "notebooks" / "solutions"
NOTEBOOKS = {"01": "01_noisy_layer", "02": "02_reward_terms", "03": "03_env_config", "04": "04_replay_buffer",
             "05": "05_madqn_loop"}


def solution(step: str):
    path = SOLUTIONS / f"step{step}.py"
    spec = importlib.util.spec_from_file_location(f"solutions_step{step}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


step01, step02, step03, step04, step05 = (solution(s) for s in ("01", "02", "03", "04", "05"))
NOTEBOOKS |= {"06": "06_what_makes_a_platoon_overtake", "07": "07_three_density_comparison"}
step06, step07 = solution("06"), solution("07")


@pytest.mark.parametrize("step", NOTEBOOKS)
def test_every_solution_is_named_in_its_notebook(step):
    """The notebook's exercises point to the solution file and name each of its public functions."""
    cells = json.loads((ROOT / "notebooks" / f"{NOTEBOOKS[step]}.ipynb").read_text())["cells"]
    text = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
    assert f"solutions/step{step}.py" in text
    module = solution(step)
    public = [n for n, v in vars(module).items() if callable(v) and getattr(v, "__module__", "") == module.__name__
              and not n.startswith("_")]
    exercises = [n for n in public if f"`{n}(" in text]
    assert len(exercises) >= 2, f"notebook {step} names fewer than 2 solution functions: {exercises}"
    helpers = {"q_network_layers", "terms_by_hand", "worked_example_terms", "total"}
    assert not set(public) - set(exercises) - helpers, f"solutions not named in notebook {step}"


# ----- step 1: the noisy layer --------------------------------------------------------------------------------------
def test_01_sigma0_zero_is_a_plain_linear_layer():
    """Oracle: torch's own nn.Linear. With σ0 = 0 equal in training mode for every draw (and per row); with
    σ0 = 0.5 only in evaluation mode."""
    from platoon.noisy import NoisyLinear

    torch.manual_seed(0)
    x = torch.randn(6, 7)
    zero = NoisyLinear(7, 3, sigma0=0.0)
    plain = step01.plain_linear_of(zero)
    assert type(plain) is torch.nn.Linear
    for draw in range(5):
        zero.reset_noise()
        assert torch.equal(zero(x), plain(x))
        assert torch.equal(zero.forward_per_row(x), plain(x))
    noisy = NoisyLinear(7, 3, sigma0=0.5)
    assert not torch.allclose(noisy(x), step01.plain_linear_of(noisy)(x))
    assert torch.equal(noisy.eval()(x), step01.plain_linear_of(noisy)(x))


@pytest.mark.parametrize("factorised", [True, False])
def test_01_output_mean_and_variance_match_monte_carlo(factorised):
    """Oracle: the layer's own noise, 200,000 factorised draws in one forward_per_row pass, or 20,000
    reset_noise() draws of independent noise; mean within 5 standard errors, variance within 5%."""
    from platoon.noisy import NoisyLinear

    torch.manual_seed(1)
    layer = NoisyLinear(4, 3, sigma0=0.5 if factorised else 0.3, factorised=factorised)
    with torch.no_grad():
        layer.weight_sigma.mul_(torch.rand(3, 4) + 0.5)  # unequal σ entries, as after some training
    x = torch.tensor([1.0, -2.0, 0.5, 3.0])
    mean, var = step01.output_mean_and_variance(layer, x)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        if factorised:
            ys = layer.forward_per_row(x.expand(200_000, 4), g)
        else:
            ys = []
            for _ in range(20_000):
                layer.reset_noise(g)
                ys.append(layer(x))
            ys = torch.stack(ys)
    ys = ys.double()
    assert torch.all((ys.mean(0) - mean.double()).abs() < 5 * (ys.std(0) / math.sqrt(len(ys))))
    torch.testing.assert_close(ys.var(0), var.double(), rtol=0.05, atol=0)
    if factorised:  # narrower than independent noise at the same σ
        assert torch.all(var < (layer.weight_sigma ** 2) @ (x ** 2) + layer.bias_sigma ** 2)


@pytest.mark.parametrize("vehicles", [5, 8])
def test_01_initial_mean_abs_sigma_of_the_q_network(vehicles):
    """Oracle: mean_abs_sigma of step 5's QNetwork, freshly built, and of NoisyLinear layers of the sizes the
    exercise states (the route without step 5); those sizes are the QNetwork's."""
    from platoon.madqn import QNetwork
    from platoon.noisy import NoisyLinear, mean_abs_sigma, noisy_layers

    sizes = step01.q_network_layers(vehicles)
    assert sizes == [(m.in_features, m.out_features) for m in noisy_layers(QNetwork(vehicles))]
    for sigma0 in (0.5, 0.1):
        got = mean_abs_sigma(QNetwork(vehicles, noisy=True, sigma0=sigma0))
        assert got == pytest.approx(step01.initial_mean_abs_sigma(vehicles, sigma0), rel=1e-5)
        by_hand = mean_abs_sigma(torch.nn.ModuleList([NoisyLinear(p, q, sigma0) for p, q in sizes]))
        assert by_hand == pytest.approx(step01.initial_mean_abs_sigma(vehicles, sigma0), rel=1e-5)
    assert step01.initial_mean_abs_sigma(5, 0.5) == pytest.approx(0.0453, abs=5e-5)


@pytest.mark.parametrize("factorised", [True, False])
def test_01_gaussians_per_reset_counts_the_numbers_drawn(factorised, monkeypatch):
    """Oracle: count every element torch.randn returns while reset_noise() runs over a Q-network of that kind."""
    from platoon import noisy
    from platoon.madqn import QNetwork

    net = QNetwork(5, noisy=True)
    if not factorised:
        for name, child in list(net.named_children()):
            setattr(net, name, noisy.NoisyLinear(child.in_features, child.out_features, factorised=False))
    drawn = []
    real = torch.randn

    def counting(*args, **kwargs):
        out = real(*args, **kwargs)
        drawn.append(out.numel())
        return out

    monkeypatch.setattr(noisy.torch, "randn", counting)
    assert noisy.reset_noise(net) == 5
    assert sum(drawn) == step01.gaussians_per_reset(5, factorised)
    assert (step01.gaussians_per_reset(5, True), step01.gaussians_per_reset(5, False)) == (670, 27141)


# ----- step 2: the reward ---------------------------------------------------------------------------------------------
def module_rewards(av_lane=step02.AV_LANE, config=None):
    """platoon.rewards' terms for the worked example, its inputs set up as the notebook does."""
    from platoon.rewards import agent_rewards

    x, lane = np.array(step02.AV_X), np.array(av_lane)
    d_headway = []
    for i in range(4):
        ahead = [x[j] - x[i] for j in range(4) if lane[j] == lane[i] and x[j] > x[i]]
        ahead += [step02.HDV_X - x[i]] if step02.HDV_LANE == lane[i] and step02.HDV_X > x[i] else []
        d_headway.append(min(ahead, default=np.inf))
    dx = np.concatenate([[np.inf], x[:-1] - x[1:]])
    same = np.concatenate([[False], lane[:-1] == lane[1:]])
    return agent_rewards(np.array(step02.AV_SPEED), np.zeros(4, bool), np.array(d_headway), dx, same, config)


@pytest.mark.parametrize("weights", [(200.0, 1.0, 4.0, 10.0), (200.0, 1.0, 0.0, 5.0), (200.0, 1.0, 4.0, 5.0)])
def test_02_totals_with_other_weights(weights):
    from platoon.rewards import RewardConfig

    expected = module_rewards(config=RewardConfig(weights=weights))["total"]
    np.testing.assert_allclose(step02.totals_with_weights(weights), expected, rtol=1e-12)
    default = module_rewards()
    doubled = step02.totals_with_weights((200.0, 1.0, 4.0, 10.0))
    np.testing.assert_allclose(np.array(doubled) - default["total"], 5 * default["r_f"], rtol=1e-12, atol=1e-12)


def test_02_penalty_only_changes_exactly_the_agents_with_a_long_headway():
    from platoon.rewards import RewardConfig

    literal = module_rewards()["total"]
    penalty = module_rewards(config=RewardConfig(penalty_only=True))["total"]
    # AV 3 is at exactly t_h: r_h = log 30 - log 1.2 - log 25 = 0 up to rounding, which min(0, .) may move by 1e-15
    changed = {i: (literal[i], penalty[i]) for i in range(4) if abs(literal[i] - penalty[i]) > 1e-9}
    got = step02.penalty_only_changes()
    assert sorted(got) == sorted(changed) == [0, 1]
    np.testing.assert_allclose([got[i] for i in changed], [changed[i] for i in changed], rtol=1e-12)


@pytest.mark.parametrize("penalty_only", [False, True])
def test_02_best_gap_for_a_follower(penalty_only):
    """Oracle: a 0.1 m grid search over the module's r_h and r_f (the gaps i/10 hit 60 and 150 exactly)."""
    from platoon.rewards import following_reward, headway_reward

    gaps = np.arange(1, 3001) / 10  # 0.1 .. 300 m
    value = 4 * headway_reward(gaps, 25.0, penalty_only=penalty_only) + 5 * following_reward(gaps, True)
    gap, best = step02.best_gap(25.0, penalty_only)
    assert gap == gaps[np.argmax(value)] and best == pytest.approx(value.max(), rel=1e-12)
    assert gap == (60.0 if penalty_only else 150.0)


def test_02_av3_in_lane_1_against_the_environment():
    """Oracle: the env of step 3 on the same placed scene computes the neighbours, d_headway, r_f, totals and local
    rewards itself (its reward, as after a step, on the vehicles where they are)."""
    from platoon.env import make_env
    from platoon.scripted import hand_scene

    neighbours, r_f3, totals, local = step02.av3_in_lane_1()
    avs = [(x, lane, v) for x, lane, v in zip(step02.AV_X, (1, 1, 0, 1), step02.AV_SPEED)]
    env = hand_scene(make_env("low"), avs, [(step02.HDV_X, step02.HDV_LANE, step02.HDV_SPEED)])
    vehicles = env.controlled_vehicles + env.hdvs
    x = np.array([v.position[0] for v in vehicles])
    lane = np.array([v.lane_index[2] for v in vehicles])
    assert neighbours == env.close_neighbours(x, lane, 4)
    terms = env._agent_terms(env._snapshot())
    assert r_f3 == pytest.approx(terms["r_f"][3], rel=1e-12)
    np.testing.assert_allclose(totals, terms["total"], rtol=1e-12)
    np.testing.assert_allclose(local, terms["local"], rtol=1e-12)
    before = np.array([*step02.AV_LANE, *lane[4:]])  # the notebook's neighbours, AV 3 still in lane 0
    assert [sorted(n) for n in step02.NEIGHBOURS] == env.close_neighbours(x, before, 4)


# ----- step 3: the environment ----------------------------------------------------------------------------------------
def test_03_pettingzoo_presets_and_api_test():
    """Oracle: PettingZoo's parallel_api_test (run by the solution) and the scenes train itself builds."""
    from platoon import madqn, settings
    from platoon.env import make_env
    from platoon.pettingzoo_env import parallel_env

    differences = step03.pettingzoo_preset_differences()
    default, paper = parallel_env().env.config, parallel_env(preset="paper").env.config
    train_default = make_env("low", **madqn.TrainConfig().env_config).config
    train_paper = make_env("low", **settings.merge(settings.PRESETS["paper"], {})["env_config"]).config
    actual = {}
    fields = [f.name for f in dataclasses.fields(default["reward"])]
    for key in [k for k in default if k != "reward"] + fields:  # every key, the reward field by field
        get = (lambda c, k=key: getattr(c["reward"], k)) if key in fields else (lambda c, k=key: c[k])
        assert get(default) == get(train_default) and get(paper) == get(train_paper)
        if get(default) != get(paper):
            actual[key] = (get(default), get(paper))
    assert differences == actual


@pytest.mark.parametrize("penalty_only", [False, True])
def test_03_placed_scene_rewards_against_the_stepped_env(penalty_only):
    """Oracle: the env's info after one IDLE step of the placed scene, the paper's scene (make_env's defaults),
    with the reward changed through the env config."""
    from platoon.env import IDLE, make_env
    from platoon.scripted import hand_scene

    for weights in ((200.0, 1.0, 4.0, 5.0), (200.0, 1.0, 8.0, 5.0)):
        env = hand_scene(make_env("low", reward={"weights": weights, "penalty_only": penalty_only}),
                         step03.AVS, step03.HDVS)
        _, _, terminated, _, info = env.step([IDLE] * 4)
        assert not terminated
        np.testing.assert_allclose(np.diff([v.position[0] for v in env.controlled_vehicles]), [-40, -45, -45],
                                   atol=1e-9)  # nothing accelerated: the gaps are those placed
        totals, local = step03.placed_scene_rewards(weights, penalty_only)
        np.testing.assert_allclose(totals, info["rewards"]["total"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(local, info["agents_rewards"], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("vehicles_count", [5, 3])
def test_03_placed_scene_observation_against_highway_env(fast, vehicles_count):
    """Oracle: highway-env's own KinematicObservation (fast_observation=False), and the numpy one."""
    from platoon.env import make_env
    from platoon.scripted import hand_scene

    env = hand_scene(make_env("low", fast_observation=fast, vehicles_count=vehicles_count), step03.AVS, step03.HDVS)
    obs = env.observation_type.observe()
    for agent in range(4):
        np.testing.assert_allclose(obs[agent], step03.placed_scene_observation(agent, vehicles_count), atol=1e-6)


def test_03_two_decisions_per_second_against_the_stepped_env():
    """Oracle: step the env with policy_frequency=2; count the physics frames and measure the distance driven."""
    from platoon.env import IDLE, make_env
    from platoon.scripted import hand_scene

    answer = step03.decision_timing(2, 5, 100, 25.0)
    env = hand_scene(make_env("low", policy_frequency=2), [(100.0, 1, 25.0), (55.0, 1, 25.0), (10.0, 1, 25.0),
                                                           (-35.0, 1, 25.0)], [])
    frames = []
    step = env.road.step
    env.road.step = lambda dt: (frames.append(dt), step(dt))
    x0 = env.controlled_vehicles[0].position[0]
    _, _, _, _, _ = env.step([IDLE] * 4)
    assert len(frames) == answer["frames_per_decision"]
    assert sum(frames) == pytest.approx(answer["seconds_per_decision"])
    assert env.controlled_vehicles[0].position[0] - x0 == pytest.approx(answer["metres_per_decision"])
    decisions, truncated = 1, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step([IDLE] * 4)
        decisions += 1
        assert not terminated
    assert decisions == 100 and sum(frames) == pytest.approx(answer["episode_seconds"])
    assert answer == {"frames_per_decision": 2, "seconds_per_decision": 0.4, "episode_seconds": 40.0,
                      "metres_per_decision": 10.0}


# ----- step 4: the replay buffer --------------------------------------------------------------------------------------
@pytest.mark.parametrize("vehicles", [5, 8])
def test_04_memory_for_v_vehicles(vehicles):
    from platoon.replay import ReplayBuffer

    assert step04.buffer_bytes(vehicles, 1000) == ReplayBuffer(1000, (vehicles, 5)).nbytes
    assert step04.transition_bytes(vehicles) == ReplayBuffer(1, (vehicles, 5)).nbytes
    assert (step04.transition_bytes(5), step04.buffer_bytes(8)) == (213, 33_300_000)


@pytest.mark.parametrize("capacity,steps", [(10, 4), (24, 9), (7, 3), (100, 2)])
def test_04_ring_after_pushes(capacity, steps):
    """Oracle: the buffer itself, each transition's reward marking (step, agent)."""
    from platoon.replay import ReplayBuffer

    ring = ReplayBuffer(capacity, (1,))
    for step in range(steps):
        ring.push(np.zeros((4, 1)), np.zeros(4, np.int64), 10.0 * step + np.arange(4), np.zeros((4, 1)),
                  np.zeros(4, bool))
    slots, pos, size = step04.ring_after(capacity, 4, steps)
    marks = [None if i >= len(ring) else divmod(int(ring.reward[i]), 10) for i in range(capacity)]
    assert (slots, pos, size) == (marks, ring.pos, len(ring))


def test_04_distinct_transitions_in_a_minibatch():
    """Oracle: 3,000 minibatches of 128 from the buffer's own sample, slots marked by the reward."""
    from platoon.replay import ReplayBuffer

    n, b = 1000, 128
    buffer = ReplayBuffer(n, (1,), seed=0)
    buffer.push(np.zeros((n, 1)), np.zeros(n, np.int64), np.arange(n, dtype=np.float32), np.zeros((n, 1)),
                np.zeros(n, bool))
    distinct = np.array([len(np.unique(buffer.sample(b).reward)) for _ in range(3000)])
    expected, all_distinct = step04.distinct_in_minibatch(n, b)
    assert abs(distinct.mean() - expected) < 5 * distinct.std() / np.sqrt(len(distinct))
    assert (distinct == b).mean() <= 10 * all_distinct + 0.002
    assert expected == pytest.approx(120.2, abs=0.05)


# ----- step 6: the sweep runner and the learned test ------------------------------------------------------------------
STUDY = ROOT / "results" / "study"
WINNER = "low-noisynet-default+dqfd+av-flags+supervisor"  # the one cell of the second screen that learned


def committed_screen():
    """The committed second screen (cells `default+...`, without the finalist's cells after the choice):
    {cell: (finished runs, learned.learned_row)}."""
    from platoon import learned, study, study_cells, sweep

    cells = {name: values for name, values in study.grid(study_cells.STUDY_CELLS).items()
             if "-default+" in name and f"-{study_cells.FINALIST}+" not in name}  # the screen, not what came after it
    runs = sweep.plan(cells, [0, 1, 2], STUDY)
    refs = learned.read_references(STUDY)
    screen = {}
    for cell in cells:
        group = [r for r in runs if r.cell == cell and sweep.is_done(r)]
        if group and cell in refs:
            screen[cell] = (group, learned.learned_row(group, refs[cell]))
    return screen


def test_06_exact_bootstrap_ci_against_scipys_bootstrap():
    """Oracle: scipy's percentile bootstrap (9,999 resamples): equal for 3 seeds, where both are [min, max]; within
    3% of the range for 4-6 seeds; narrower than stats.t_interval at 5 seeds; the committed default cell's d_k."""
    from scipy.stats import bootstrap

    from platoon import stats, sweep

    rng = np.random.default_rng(6)
    for n in (3, 4, 5, 6):
        for _ in range(4):
            d = rng.normal(10, 20, n)
            mean, low, high = step06.exact_bootstrap_ci(d)
            ci = bootstrap((d,), np.mean, method="percentile", random_state=0).confidence_interval
            assert mean == pytest.approx(d.mean())
            np.testing.assert_allclose([low, high], [ci.low, ci.high], atol=0.03 * np.ptp(d))
            if n == 3:
                np.testing.assert_allclose([low, high], [d.min(), d.max()], rtol=1e-12)
            if n == 5:
                assert d.min() < low and high < d.max()
                t_low, t_high = stats.t_interval(d)[1:]
                assert t_low < low and high < t_high
    group, test = committed_screen()[WINNER]
    d = np.array([sweep.final_eval(r)["mean_return"] for r in group]) - test["constant"]
    np.testing.assert_allclose(step06.exact_bootstrap_ci(d), (d.mean(), d.min(), d.max()), rtol=1e-12)


def test_06_sign_flip_p_value_against_scipys_permutation_test():
    """Oracle: scipy.stats.permutation_test, one sample (sign flips), exact (n_resamples=inf), one-sided."""
    from scipy.stats import permutation_test

    from platoon import sweep

    rng = np.random.default_rng(7)
    for n in (2, 3, 4, 5, 7):
        for _ in range(3):
            d = rng.normal(5, 10, n)
            oracle = permutation_test((d,), np.mean, permutation_type="samples", alternative="greater",
                                      n_resamples=np.inf).pvalue
            assert step06.sign_flip_p_value(d) == pytest.approx(oracle, abs=1e-12)
    assert step06.sign_flip_p_value([1.0, 2.0, 3.0]) == 0.125
    assert step06.sign_flip_p_value([1.0, 2.0, 3.0, 4.0, 5.0]) == 1 / 32
    group, test = committed_screen()[WINNER]
    d = np.array([sweep.final_eval(r)["mean_return"] for r in group]) - test["constant"]
    assert step06.sign_flip_p_value(d) == 0.125


def test_06_finalist_by_the_rule():
    """Oracle: hand-made rows for each branch of the rule, and the committed screen: read with the exact bootstrap
    the choice was made with, exactly one cell passes and it is the finalist (results/study/summary.md, docs/
    results.md); read with learned.learned_row's t intervals, no 3-seed cell passes."""
    from platoon import study, sweep

    row = lambda cell, low, learned, episodes=200, deviations=3: {  # noqa: E731
        "cell": cell, "vs_constant": (low + 5, low, low + 10), "learned": learned, "episodes": episodes,
        "deviations": deviations}
    assert step06.finalist([row("a", 5, False), row("b", 2, True), row("c", 1, True)]) == "b"  # passing beats higher
    assert step06.finalist([row("a", -5, False), row("b", -2, False)]) == "b"  # none passes: the top cell
    assert step06.finalist([row("a", 3.0, True, 600), row("b", 2.5, True, 200)]) == "b"  # tie: fewer episodes
    assert step06.finalist([row("a", 3.0, True, 200, 4), row("b", 2.2, True, 200, 3)]) == "b"  # then fewer deviations
    assert step06.finalist([row("a", 3.0, True, 200, 4), row("b", 1.9, True, 200, 3)]) == "a"  # 1.1 apart: no tie
    screen = committed_screen()
    rows = {r["cell"]: r for r in study.summarise([run for group, _ in screen.values() for run in group])}
    boot = []
    for cell, (group, t) in screen.items():
        R = np.array([sweep.final_eval(r)["mean_return"] for r in group])
        R0 = np.array([sweep.untrained_eval(r)["mean_return"] for r in group])
        vs_constant = step06.exact_bootstrap_ci(R - t["constant"])
        boot.append({"cell": cell, "vs_constant": vs_constant, "episodes": rows[cell]["episodes"],
                     "deviations": rows[cell]["deviations"],
                     "learned": vs_constant[1] > 0 and step06.exact_bootstrap_ci(R - R0)[1] > 0})
    assert [r["cell"] for r in boot if r["learned"]] == [WINNER] == [step06.finalist(boot)]
    assert not [cell for cell, (_, t) in screen.items() if t["learned"]]  # t intervals at 3 seeds: none


def same_check(mine: dict, theirs: dict) -> bool:
    """The same clauses in the same order, the same verdicts, the values equal to rounding."""
    return list(mine) == list(theirs) and all(
        mine[k][1] == theirs[k][1] and mine[k][0] == pytest.approx(theirs[k][0], rel=1e-9) for k in mine)


def test_06_target_by_hand_against_study_target_check():
    """Oracle: study.target_check on every committed cell of the default scene (the screen and the cells after
    the choice), and hand-made runs where each clause sits just past its bound."""
    from platoon import evaluation, learned, study, study_cells, sweep

    cells = {name: values for name, values in study.grid(study_cells.STUDY_CELLS).items() if "-default+" in name}
    runs, refs = sweep.plan(cells, [0, 1, 2], STUDY), learned.read_references(STUDY)
    checked = 0
    for cell in cells:
        evals = [sweep.final_eval(r) for r in runs if r.cell == cell and sweep.is_done(r)]
        if len(evals) == 3 and "two-phase" in refs.get(cell, {}):
            assert same_check(step06.target_by_hand(evals, refs[cell], "low"),
                              study.target_check(evals, refs[cell], "low")), cell
            checked += 1
    assert checked >= 30
    keys = ("mean_return", "collision_rate", "own_lane_overtake_rate", "cohesion", "train_wall_s")
    evals = [dict(zip(keys, v)) for v in ((181.0, 0.06, 0.29, 0.49, 901), (182.0, 0.0, 0.5, 0.6, 1),
                                          (183.0, 0.1, 0.2, 0.3, 1))]
    refs = {p: {"mean_return": 0.0} for p in evaluation.REFERENCE_POLICIES}
    refs["constant:IDLE"]["mean_return"], refs["scripted"]["mean_return"], refs["two-phase"]["mean_return"] = \
        152.1, 214.2, 182.0
    for density in ("low", "middle", "high"):
        mine, theirs = step06.target_by_hand(evals, refs, density), study.target_check(evals, refs, density)
        assert same_check(mine, theirs), density
    assert [met for _, met in step06.target_by_hand(evals, refs, "high").values()] == [False] * 7
    # every clause exactly at its bound is met: +30 (every seed above the constant), 0.05, 0.5, 0.5, 900 s
    at = [dict(zip(keys, v)) for v in ((180.0, 0.0, 0.4, 0.4, 10), (183.0, 0.05, 0.5, 0.5, 900),
                                       (190.0, 0.1, 0.6, 0.6, 1))]
    refs["constant:IDLE"]["mean_return"], refs["scripted"]["mean_return"] = 153.0, 200.0
    assert [met for _, met in step06.target_by_hand(at, refs, "low").values()] == [True] * 7
    assert same_check(step06.target_by_hand(at, refs, "low"), study.target_check(at, refs, "low"))


def test_06_exploration_score_against_study_choose_exploration(monkeypatch):
    """Oracle: exploration.choose_exploration's scores on the committed screen (every value with all its seeds), and the
    median instead of the mean on hand-picked numbers."""
    from platoon import exploration

    monkeypatch.chdir(ROOT)  # the screen's folders are named from the repo's root
    choice = exploration.choose_exploration()
    known = 0
    for (setting, algo), c in choice.items():
        for value, score in c["scores"].items():
            mine = step06.exploration_score(ROOT, exploration.SCREEN_SETTINGS[setting][1], "results/exploration",
                                            setting, algo, value, exploration.CURRENT[algo])
            assert (mine is None) == (score is None), (setting, algo, value)
            if score is not None:
                assert mine == pytest.approx(score, rel=1e-12)
                known += 1
    assert known >= 4  # at least the four current values (the comparisons' runs)
    low = step06.exploration_score(ROOT, exploration.SCREEN_SETTINGS["paper"][1], "results/exploration", "paper",
                                   "noisynet", "sigma0-0.5", "sigma0-0.5", statistic=np.median)
    assert low > choice["paper", "noisynet"]["scores"]["sigma0-0.5"]  # two crashed seeds pull the mean, not the median


# ----- step 7: the comparison's statistics ----------------------------------------------------------------------------
COMPARE_PAPER = ROOT / "results" / "compare-paper-before-screen"


def test_07_iqm_against_rliable_and_scipy():
    """Oracle: rliable's aggregate_iqm, scipy's trim_mean and tables.rliable_scores' point estimate."""
    from rliable import metrics
    from scipy.stats import trim_mean

    from platoon import tables

    rng = np.random.default_rng(8)
    for n in range(1, 13):
        x = rng.normal(100, 30, n)
        assert step07.iqm(x) == pytest.approx(trim_mean(x, 0.25), rel=1e-12)
        assert step07.iqm(x) == pytest.approx(metrics.aggregate_iqm(x[:, None]), rel=1e-12)
    x = np.array([5.0, 1.0, 4.0, 100.0, 2.0])
    assert step07.iqm(x) == pytest.approx(11 / 3)
    assert step07.iqm(x) == pytest.approx(tables.rliable_scores(x, x[::-1], reps=50)["iqm_x"])


def test_07_exact_iqm_ci_against_rliable_and_scipy():
    """Oracle: tables.rliable_scores (rliable's stratified bootstrap, 2,000 resamples) and scipy's percentile
    bootstrap of trim_mean, within 3% of the seeds' range; for 5 seeds the ends lie between the two lowest and
    between the two highest seeds; and the committed paper-literal runs at low density."""
    from scipy.stats import bootstrap, trim_mean

    from platoon import compare, sweep, tables

    rng = np.random.default_rng(9)
    for n in (4, 5, 6):
        for _ in range(3):
            x, y = rng.normal(100, 30, n), rng.normal(90, 30, n)
            low, high = step07.exact_iqm_ci(x)
            rliable_ci = tables.rliable_scores(x, y, reps=2000)["iqm_x_ci"]
            ci = bootstrap((x,), lambda a, axis=-1: trim_mean(a, 0.25, axis=axis), method="percentile",
                           random_state=0).confidence_interval
            np.testing.assert_allclose([low, high], rliable_ci, atol=0.03 * np.ptp(x))
            np.testing.assert_allclose([low, high], [ci.low, ci.high], atol=0.03 * np.ptp(x))
            if n == 5:
                s = np.sort(x)
                assert s[0] <= low <= s[1] and s[3] <= high <= s[4]
    groups = tables.finished(compare.comparison("paper-before-screen", out=COMPARE_PAPER))
    scores = [[sweep.final_eval(r)["mean_return"] for r in groups[("low", a)]] for a in ("noisynet", "madqn")]
    row = tables.rliable_scores(*scores, reps=2000)
    np.testing.assert_allclose(step07.exact_iqm_ci(scores[0]), row["iqm_x_ci"], atol=0.03 * np.ptp(scores[0]))
    for n in (3, 4, 5):  # exactly: the C(2n-1, n) multisets with their multinomial weights, the inverse CDF
        x = rng.normal(100, 30, n)
        atoms = []
        for counts in itertools.product(range(n + 1), repeat=n):
            if sum(counts) == n:
                sample = np.repeat(x, counts)
                atoms.append((trim_mean(sample, 0.25), math.factorial(n) / math.prod(map(math.factorial, counts))))
        atoms.sort()
        values, cdf = np.array([a for a, _ in atoms]), np.cumsum([w for _, w in atoms]) / n ** n
        inverse = [values[np.argmax(cdf >= q - 1e-12)] for q in (0.025, 0.975)]
        np.testing.assert_allclose(step07.exact_iqm_ci(x), inverse, rtol=1e-12)


def test_07_probability_of_improvement_against_rliable_and_mann_whitney():
    """Oracle: rliable's probability_of_improvement, scipy's Mann-Whitney U / (n m), tables.rliable_scores."""
    from rliable import metrics
    from scipy.stats import mannwhitneyu

    from platoon import tables

    rng = np.random.default_rng(10)
    for n, m in ((5, 5), (3, 4), (6, 2)):
        for _ in range(3):
            x, y = np.round(rng.normal(10, 3, n)), np.round(rng.normal(9, 3, m))  # rounded: ties happen
            got = step07.probability_of_improvement(x, y)
            assert got == pytest.approx(mannwhitneyu(x, y).statistic / (n * m), abs=1e-12)
            if not np.array_equal(x, y):
                assert got == pytest.approx(metrics.probability_of_improvement(x[:, None], y[:, None]), abs=1e-12)
            assert got == pytest.approx(tables.rliable_scores(x, y, reps=50)["poi"], abs=1e-12)
    assert step07.probability_of_improvement([2.0, 3.0], [1.0, 3.0]) == 0.625


@pytest.mark.parametrize("density", ["low", "middle", "high"])
def test_07_last_interval_ratio_against_interval_returns(density):
    """Oracle: tables.interval_returns on the committed paper-literal runs (results/compare-paper-before-screen)."""
    from platoon import compare, tables

    groups = tables.finished(compare.comparison("paper-before-screen", out=COMPARE_PAPER))
    means = [np.mean([tables.interval_returns(r)[-1] for r in groups[(density, a)]]) for a in ("noisynet", "madqn")]
    got = step07.last_interval_ratio(COMPARE_PAPER, density)
    np.testing.assert_allclose(got, [*means, means[0] / means[1]], rtol=1e-12)
    if density == "low":
        assert round(got[2], 2) == 0.35


# ----- step 5: the training loop --------------------------------------------------------------------------------------
def stand_in(q_values):
    """A stand-in network for td_target: the same Q-values (5,) for every row of its input."""
    return lambda obs: torch.tensor([list(q_values)] * len(obs), dtype=torch.float32)


def test_05_td_target_by_hand_against_td_target():
    """Oracle: madqn.td_target on a stand-in target network with the exercise's Q-values (and random ones), the
    reward scaled as learn scales it; and learn itself, whose loss on a zero online network is y²."""
    from platoon.madqn import QNetwork, TrainConfig, learn, td_target
    from platoon.replay import Batch

    rng = np.random.default_rng(0)
    q_next = (0.2, 0.5, -0.1, 0.4, 0.0)
    cases = [(5.0, q_next, 0.99, 0.01), (5.0, q_next, 0.99, 1.0)] + [
        (float(rng.normal(0, 100)), tuple(rng.normal(size=5)), float(rng.uniform(0.5, 1)),
         float(rng.choice([0.01, 1.0]))) for _ in range(20)]
    for reward, q, gamma, scale in cases:
        for terminated in (False, True):
            y = td_target(stand_in(q), torch.tensor([scale * reward]), torch.zeros(1, 5, 5),
                          torch.tensor([float(terminated)]), gamma)
            assert step05.td_target_by_hand(reward, q, terminated, gamma, scale) == pytest.approx(
                float(y[0]), rel=1e-5, abs=1e-6)
        zero = QNetwork(noisy=False)
        with torch.no_grad():
            for p in zero.parameters():
                p.zero_()
        batch = Batch(torch.zeros(1, 5, 5), torch.tensor([1]), torch.tensor([reward]), torch.zeros(1, 5, 5),
                      torch.zeros(1))
        cfg = TrainConfig(algo="madqn", gamma=gamma, reward_scale=scale)
        loss = learn(zero, stand_in(q), torch.optim.SGD(zero.parameters(), lr=0.0), batch, cfg, None)
        y_hand = step05.td_target_by_hand(reward, q, False, gamma, scale)
        assert math.sqrt(loss) == pytest.approx(abs(y_hand), rel=1e-4, abs=1e-5)  # float32 arithmetic in learn
    answers = [step05.td_target_by_hand(), step05.td_target_by_hand(terminated=True),
               step05.td_target_by_hand(reward_scale=1.0)]
    assert answers == pytest.approx([0.545, 0.05, 5.495])


def test_05_margin_loss_by_hand_against_margin_loss():
    """Oracle: dqfd.margin_loss, for every expert action on the exercise's Q-values and on random ones."""
    from platoon.dqfd import margin_loss

    rng = np.random.default_rng(1)
    rows = [((0.10, 0.30, 0.28, 0.20, 0.05), 0.05)] + [(tuple(rng.normal(size=5)), float(rng.uniform(0, 1)))
                                                       for _ in range(20)]
    for q, margin in rows:
        got = step05.margin_loss_by_hand(q, range(5), margin)
        expected = margin_loss(torch.tensor([list(q)] * 5, dtype=torch.float64), torch.arange(5), margin)
        np.testing.assert_allclose(got, expected.numpy(), rtol=1e-12, atol=1e-12)
    assert step05.margin_loss_by_hand() == pytest.approx([0.03, 0.07, 0.30])


@pytest.mark.parametrize("demos,pretrain", [(0, 15), (3, 15), (3, 0)])
def test_05_target_copies_counted_by_a_spy(monkeypatch, demos, pretrain):
    """Oracle: a spy on madqn.update_target during a real train run (N⁻ = 7), as tests/test_madqn.py does."""
    from platoon import madqn

    copies = []
    real = madqn.update_target
    monkeypatch.setattr(madqn, "update_target", lambda q, t: (copies.append(1), real(q, t)))
    cfg = madqn.TrainConfig(episodes=4, warmup_steps=20, batch_size=16, buffer_capacity=1_000, target_period=7,
                            eval_every=0, checkpoint_every=2, env_config={"duration": 10}, demo_episodes=demos,
                            demo_pretrain_steps=pretrain)
    result = madqn.train(cfg, progress=False)
    steps = sum(r["steps"] for r in result["episodes"])
    assert len(copies) == step05.target_copies(pretrain, 7, steps, demos > 0)
    assert (step05.target_copies(), step05.target_copies(demos=False)) == (52, 41)


def test_05_demo_counts_against_the_buffers_and_a_run(monkeypatch):
    """Oracle: the demonstration buffer itself (its length and capacity), mixed_batch's is_demo, and the rows a
    real train run samples from the demonstration buffer (pre-training, then the mixed minibatches), counted by
    wrapping the sample method of the buffer dqfd.empty_buffer makes for it."""
    from platoon import dqfd, madqn
    from platoon.scenes import DEFAULT_ENV_CONFIG

    cfg = madqn.TrainConfig(episodes=2, warmup_steps=10, batch_size=16, eval_every=0, checkpoint_every=2,
                            demo_episodes=2, demo_pretrain_steps=7,
                            env_config={**DEFAULT_ENV_CONFIG, "duration": 15})
    demos = dqfd.demonstrations(cfg)
    assert not demos.terminated.any()  # the exercise's premise: no scripted episode crashed
    counts = step05.demo_counts(2, 15, 4, 128, cfg.demo_fraction)
    assert counts["transitions"] == len(demos) == demos.capacity
    _, is_demo = dqfd.mixed_batch(demos, demos, madqn.TrainConfig(batch_size=128))
    assert (counts["demo_rows"], counts["replay_rows"]) == (int(is_demo.sum()), int((~is_demo).sum()))

    drawn = []
    real = dqfd.empty_buffer

    def counting(config, env):
        buffer = real(config, env)
        sample = buffer.sample
        buffer.sample = lambda n: (drawn.append(n), sample(n))[1]
        return buffer

    monkeypatch.setattr(dqfd, "empty_buffer", counting)
    result = madqn.train(cfg, progress=False)
    steps = sum(r["steps"] for r in result["episodes"])
    counts = step05.demo_counts(2, 15, 4, 16, cfg.demo_fraction, 7, steps, 10)
    assert sum(drawn[:7]) / len(demos) == pytest.approx(counts["pretrain_draws_per_transition"])
    assert sum(drawn[7:]) / len(demos) == pytest.approx(counts["training_draws_per_transition"]) and steps > 10
    # by hand, the default: 100 x 100 x 4; round(0.5 x 128); 5,000 x 128 / 40,000; (20,000 - 1,000) x 64 / 40,000
    assert step05.demo_counts() == {"transitions": 40_000, "demo_rows": 64, "replay_rows": 64,
                                    "pretrain_draws_per_transition": 16.0, "training_draws_per_transition": 30.4}
    assert step05.demo_counts(20, demo_fraction=0.25) == {  # the previous default (preset dqfd-20)
        "transitions": 8000, "demo_rows": 32, "replay_rows": 96, "pretrain_draws_per_transition": 80.0,
        "training_draws_per_transition": 76.0}


# ----- the students' checks (notebooks/check.py): each passes the solution and fails a planted wrong answer ---------
def load_check():
    spec = importlib.util.spec_from_file_location("notebook_check", ROOT / "notebooks" / "check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CHECKS = [("01", "plain_linear_of", ()), ("01", "output_mean_and_variance", ()), ("01", "initial_mean_abs_sigma", ()),
          ("01", "gaussians_per_reset", ()), ("02", "totals_with_weights", ()), ("02", "penalty_only_changes", ()),
          ("02", "best_gap", ()), ("02", "av3_in_lane_1", ()), ("03", "pettingzoo_preset_differences", ()),
          ("03", "placed_scene_rewards", ()), ("03", "placed_scene_observation", ()), ("03", "decision_timing", ()),
          ("04", "transition_bytes", ()), ("04", "buffer_bytes", ()), ("04", "ring_after", ()),
          ("04", "distinct_in_minibatch", ()),
          ("05", "td_target_by_hand", ()), ("05", "margin_loss_by_hand", ()), ("05", "target_copies", ()),
          ("05", "demo_counts", ()), ("06", "exact_bootstrap_ci", ()), ("06", "sign_flip_p_value", ()),
          ("06", "finalist", ()), ("06", "target_by_hand", ()), ("06", "exploration_score", (ROOT,)),
          ("07", "iqm", ()), ("07", "exact_iqm_ci", ()), ("07", "probability_of_improvement", ()),
          ("07", "last_interval_ratio", (COMPARE_PAPER,))]


def off_by_a_little(value):
    """A planted wrong answer: the first number in `value` moved (a bool flipped, a name changed)."""
    if isinstance(value, bool):
        return not value
    if value is None:
        return (0, 0)
    if isinstance(value, torch.Tensor):
        return value + 0.5
    if isinstance(value, torch.nn.Linear):
        wrong = torch.nn.Linear(value.in_features, value.out_features)
        wrong.load_state_dict(value.state_dict())
        with torch.no_grad():
            wrong.bias.add_(1.0)
        return wrong
    if isinstance(value, (int, float, np.number)):
        return value + 1 if isinstance(value, (int, np.integer)) else value * 1.1 + 0.5
    if isinstance(value, str):
        return value + "-not"
    if isinstance(value, dict):
        first = next(iter(value))
        return {**value, first: off_by_a_little(value[first])}
    if isinstance(value, np.ndarray):
        return off_by_a_little(value.tolist())
    return type(value)([off_by_a_little(value[0]), *value[1:]])


@pytest.mark.parametrize("step, name, args", CHECKS, ids=[f"{s}-{n}" for s, n, _ in CHECKS])
def test_a_students_check_passes_the_solution_and_fails_a_wrong_answer(step, name, args, capsys):
    check, right = getattr(load_check(), name), getattr(solution(step), name)
    assert check(right, *args) is True and "Exercise" not in capsys.readouterr().out  # silent on a right answer
    assert check(lambda *a, **k: off_by_a_little(right(*a, **k)), *args) is False
    hint = [line for line in capsys.readouterr().out.splitlines() if line.startswith("Exercise")]
    assert len(hint) == 1 and "not yet" in hint[0]  # one line that says what is wrong

    def not_written(*a, **k):
        raise NotImplementedError

    assert check(not_written, *args) is None and "not attempted" in capsys.readouterr().out


@pytest.mark.parametrize("step", sorted(NOTEBOOKS))
def test_every_exercise_has_a_check(step):
    """The notebook's check cell calls the check of every solution function, and notebooks/check.py has one each."""
    cells = json.loads((ROOT / "notebooks" / f"{NOTEBOOKS[step]}.ipynb").read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    names = [n for s, n, _ in CHECKS if s == step]
    public = [n for n, v in vars(solution(step)).items() if callable(v) and getattr(v, "__module__", "").startswith(
        "solutions_step") and not n.startswith("_")]
    helpers = {"q_network_layers", "terms_by_hand", "worked_example_terms", "total"}
    assert sorted(names) == sorted(set(public) - helpers)
    assert all(f"check.{n}({n}" in code for n in names)
