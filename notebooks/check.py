"""Checks for the exercises of the notebooks: each grades your own function against an oracle (the module the
exercise is about, or scipy / rliable) on the exercise's numbers and on random ones. A right answer prints nothing;
a wrong one prints one line with a hint; a function that still raises NotImplementedError says so. Each returns
True, False or None (not attempted). `tests/test_exercises.py` runs every check with the worked solution (it
passes) and with a planted wrong answer (it fails).

    import check
    check.td_target_by_hand(td_target_by_hand)
"""
from __future__ import annotations

import functools
import itertools

import numpy as np
import torch


def grades(exercise: str):
    """Turn an oracle comparison (raising AssertionError with a hint) into a check: silent and True when right,
    one printed line and False when wrong, None when the function is not written yet."""
    def wrap(compare):
        @functools.wraps(compare)
        def check(fn, *args, **kwargs):
            try:
                compare(fn, *args, **kwargs)
            except NotImplementedError:
                print(f"{exercise}: not attempted yet (the function still raises NotImplementedError)")
                return None
            except AssertionError as hint:
                print(f"{exercise}: not yet: {hint}")
                return False
            return True
        return check
    return wrap


def close(got, expected, what: str, rel: float = 1e-5, abs_: float = 1e-6) -> None:
    got, expected = np.asarray(got, dtype=float), np.asarray(expected, dtype=float)
    assert got.shape == expected.shape, f"{what}: expected shape {expected.shape}, got {got.shape}"
    assert np.allclose(got, expected, rtol=rel, atol=abs_), f"{what}: expected {np.round(expected, 6).tolist()}, " \
                                                            f"got {np.round(got, 6).tolist()}"


# ----- notebook 01 -----------------------------------------------------------------------------------------------
@grades("Exercise 1 (σ0 = 0)")
def plain_linear_of(fn):
    from platoon.noisy import NoisyLinear

    torch.manual_seed(0)
    x = torch.randn(6, 7)
    for sigma0 in (0.0, 0.5):
        noisy = NoisyLinear(7, 3, sigma0=sigma0).eval()  # the mean network: W = μ
        plain = fn(noisy)
        assert isinstance(plain, torch.nn.Linear), f"expected a torch.nn.Linear, got {type(plain).__name__}"
        assert torch.allclose(plain(x), noisy(x)), "its output is not the mean network's (hint: w = μ^w, b = μ^b)"


@grades("Exercise 2 (the spread of one output)")
def output_mean_and_variance(fn):
    from platoon.noisy import NoisyLinear

    torch.manual_seed(1)
    x = torch.tensor([1.0, -2.0, 0.5, 3.0])
    layer = NoisyLinear(4, 3, sigma0=0.5)
    with torch.no_grad():
        ys = layer.forward_per_row(x.expand(100_000, 4), torch.Generator().manual_seed(2)).double()
    mean, var = fn(layer, x)
    close(mean, ys.mean(0), "E[y] over 100,000 factorised draws", rel=0, abs_=float(5 * ys.std(0).max() / 316))
    close(var, ys.var(0), "Var[y] over 100,000 factorised draws (hint: E f(ε)² = E|ε| = √(2/π))", rel=0.05)


def q_network_sizes(vehicles: int) -> list[tuple[int, int]]:
    """The noisy layers (p, q) of Fig. 3's Q-network for V observed vehicles, as the exercise states them."""
    return [(vehicles, 64), (2 * vehicles, 64), (2 * vehicles, 64), (192, 128), (128, 5)]


@grades("Exercise 3 (how much noise the Q-network starts with)")
def initial_mean_abs_sigma(fn):
    from platoon.noisy import NoisyLinear, mean_abs_sigma

    for vehicles, sigma0 in ((5, 0.5), (8, 0.5), (5, 0.1)):
        layers = torch.nn.ModuleList([NoisyLinear(p, q, sigma0) for p, q in q_network_sizes(vehicles)])
        close(fn(vehicles, sigma0), mean_abs_sigma(layers),
              f"mean |σ| of the V = {vehicles} network at σ0 {sigma0} (hint: every σ entry starts at σ0 / √p)")


@grades("Exercise 4 (random numbers per reset_noise)")
def gaussians_per_reset(fn):
    from platoon import noisy

    for factorised in (True, False):
        net = torch.nn.ModuleList([noisy.NoisyLinear(p, q, factorised=factorised) for p, q in q_network_sizes(5)])
        drawn, real = [], noisy.torch.randn
        noisy.torch.randn = lambda *a, **k: (lambda out: (drawn.append(out.numel()), out)[1])(real(*a, **k))
        try:  # every number torch.randn returns while reset_noise() runs
            noisy.reset_noise(net)
        finally:
            noisy.torch.randn = real
        got = fn(5, factorised)
        assert got == sum(drawn), f"{'factorised' if factorised else 'independent'} noise draws {sum(drawn)} " \
                                  f"Gaussians per reset of the V = 5 network, you said {got}"


# ----- notebook 02 -----------------------------------------------------------------------------------------------
WORKED = {"x": (200.0, 160.0, 125.0, 95.0), "lane": (1, 1, 0, 0), "speed": (29.0, 28.0, 26.0, 25.0),
          "hdv": (150.0, 0, 22.0)}  # the worked example: four AVs leader first, one HDV (x, lane, speed)


def worked_example(lane=WORKED["lane"], **config):
    """platoon.rewards' terms of the worked example with AV lanes `lane`, computed by step 3's env on the placed
    scene (it finds the headways and the neighbours itself)."""
    from platoon.env import make_env
    from platoon.scripted import hand_scene

    env = hand_scene(make_env("low", **config), list(zip(WORKED["x"], lane, WORKED["speed"])), [WORKED["hdv"]])
    return env, env._agent_terms(env._snapshot())


@grades("Exercise 1 (totals with other weights)")
def totals_with_weights(fn):
    for weights in ((200.0, 1.0, 4.0, 10.0), (200.0, 1.0, 0.0, 5.0)):
        _, terms = worked_example(reward={"weights": weights})
        close(fn(weights), terms["total"], f"the four totals with weights {weights}", rel=1e-9)


@grades("Exercise 2 (the penalty-only r_h)")
def penalty_only_changes(fn):
    _, literal = worked_example()
    _, penalty = worked_example(reward={"penalty_only": True})
    changed = sorted(i for i in range(4) if abs(literal["total"][i] - penalty["total"][i]) > 1e-9)
    got = fn()
    assert sorted(got) == changed, (f"the totals of agents {changed} change, you said {sorted(got)} (hint: "
                                    "min(0, r_h) changes only a positive r_h)")
    close([got[i] for i in changed], [(literal["total"][i], penalty["total"][i]) for i in changed],
          "(literal, penalty-only) totals", rel=1e-9)


@grades("Exercise 3 (the best gap for a follower)")
def best_gap(fn):
    from platoon.rewards import following_reward, headway_reward

    gaps = np.arange(1, 3001) / 10  # 0.1 .. 300 m
    for penalty_only in (False, True):
        value = 4 * headway_reward(gaps, 25.0, penalty_only=penalty_only) + 5 * following_reward(gaps, True)
        close(fn(25.0, penalty_only), (gaps[np.argmax(value)], value.max()), f"(gap, value) with penalty_only="
              f"{penalty_only} (hint: d_headway is clipped at the 150 m perception range)", rel=1e-9)


@grades("Exercise 4 (AV 3 moves behind AV 1)")
def av3_in_lane_1(fn):
    env, terms = worked_example(lane=(1, 1, 0, 1))
    vehicles = env.controlled_vehicles + env.hdvs
    x, lane = np.array([v.position[0] for v in vehicles]), np.array([v.lane_index[2] for v in vehicles])
    neighbours, r_f3, totals, local = fn()
    expected = env.close_neighbours(x, lane, 4)
    assert [sorted(n) for n in neighbours] == expected, f"the close neighbours are {expected}, you said {neighbours}"
    close(r_f3, terms["r_f"][3], "AV 3's r_f", rel=1e-9)
    close(totals, terms["total"], "the totals", rel=1e-9)
    close(local, terms["local"], "the local rewards (Eq. 1)", rel=1e-9)


# ----- notebook 03 -----------------------------------------------------------------------------------------------
PLACED = ([(300.0, 1, 25.0), (260.0, 1, 25.0), (215.0, 1, 25.0), (170.0, 1, 25.0)], [(320.0, 1, 25.0)])


@grades("Exercise 1 (the PettingZoo wrapper and its presets)")
def pettingzoo_preset_differences(fn):
    import dataclasses

    from platoon.pettingzoo_env import parallel_env

    default, paper = parallel_env().env.config, parallel_env(preset="paper").env.config
    fields = [f.name for f in dataclasses.fields(default["reward"])]
    expected = {}
    for key in [k for k in default if k != "reward"] + fields:
        get = (lambda c, k=key: getattr(c["reward"], k)) if key in fields else (lambda c, k=key: c[k])
        if get(default) != get(paper):
            expected[key] = (get(default), get(paper))
    got = fn()
    from platoon.provenance import plain

    assert plain(got) == plain(expected), f"the scenes differ in {sorted(expected)}: {plain(expected)}; you said " \
                                          f"{plain(got)}"


@grades("Exercise 2 (the rewards of a placed scene)")
def placed_scene_rewards(fn):
    from platoon.env import IDLE, make_env
    from platoon.scripted import hand_scene

    for weights in ((200.0, 1.0, 4.0, 5.0), (200.0, 1.0, 8.0, 5.0)):
        env = hand_scene(make_env("low", reward={"weights": weights}), *PLACED)
        info = env.step([IDLE] * 4)[4]
        totals, local = fn(weights, False)
        close(totals, info["rewards"]["total"], f"the totals with weights {weights}", rel=1e-9, abs_=1e-9)
        close(local, info["agents_rewards"], f"the local rewards with weights {weights}", rel=1e-9, abs_=1e-9)


@grades("Exercise 3 (the observation of a placed scene)")
def placed_scene_observation(fn):
    from platoon.env import make_env
    from platoon.scripted import hand_scene

    env = hand_scene(make_env("low", fast_observation=False), *PLACED)  # highway-env's own observation
    obs = env.observation_type.observe()
    for agent in range(4):
        close(fn(agent, 5), obs[agent], f"agent {agent}'s observation (hint: relative, normalised by the "
              "features_range, clipped, nearest first)", rel=0, abs_=1e-6)


@grades("Exercise 4 (two decisions per second)")
def decision_timing(fn):
    from platoon.env import IDLE, make_env
    from platoon.scripted import hand_scene

    env = hand_scene(make_env("low", policy_frequency=2), [(100.0, 1, 25.0), (55.0, 1, 25.0), (10.0, 1, 25.0),
                                                           (-35.0, 1, 25.0)], [])
    frames, step = [], env.road.step
    env.road.step = lambda dt: (frames.append(dt), step(dt))
    x0 = env.controlled_vehicles[0].position[0]
    env.step([IDLE] * 4)
    got = fn(2)
    expected = {"frames_per_decision": len(frames), "seconds_per_decision": sum(frames),
                "episode_seconds": 100 * sum(frames),
                "metres_per_decision": env.controlled_vehicles[0].position[0] - x0}
    for key, value in expected.items():
        close(got[key], value, f"{key} (hint: highway-env simulates int(f_s // f_p) frames per decision)", rel=1e-6)


# ----- notebook 04 -----------------------------------------------------------------------------------------------
@grades("Exercise 1 (memory for V vehicles)")
def transition_bytes(fn):
    from platoon.replay import ReplayBuffer

    for vehicles in (5, 8):
        expected = ReplayBuffer(1, (vehicles, 5)).nbytes
        assert fn(vehicles) == expected, f"one transition of V = {vehicles} takes {expected} bytes, you said " \
                                         f"{fn(vehicles)} (hint: obs and next_obs float32, action int64, reward " \
                                         "float32, terminated bool)"


@grades("Exercise 1 (memory for V vehicles, the whole buffer)")
def buffer_bytes(fn):
    from platoon.replay import ReplayBuffer

    for vehicles, capacity in ((5, 1000), (8, 1000)):
        expected = ReplayBuffer(capacity, (vehicles, 5)).nbytes
        assert fn(vehicles, capacity) == expected, f"a buffer of {capacity} transitions of V = {vehicles} takes " \
                                                   f"{expected} bytes, you said {fn(vehicles, capacity)}"


@grades("Exercise 2 (the ring after the pushes)")
def ring_after(fn):
    from platoon.replay import ReplayBuffer

    for capacity, steps in ((10, 4), (7, 3)):
        ring = ReplayBuffer(capacity, (1,))
        for step in range(steps):  # each transition's reward marks (step, agent)
            ring.push(np.zeros((4, 1)), np.zeros(4, np.int64), 10.0 * step + np.arange(4), np.zeros((4, 1)),
                      np.zeros(4, bool))
        marks = [None if i >= len(ring) else divmod(int(ring.reward[i]), 10) for i in range(capacity)]
        got = fn(capacity, 4, steps)
        assert tuple(got) == (marks, ring.pos, len(ring)), (
            f"capacity {capacity}, {steps} steps of 4 agents: slots {marks}, pos {ring.pos}, size {len(ring)}; "
            f"you said {got}")


@grades("Exercise 3 (distinct transitions in a minibatch)")
def distinct_in_minibatch(fn):
    from platoon.replay import ReplayBuffer

    n, b = 1000, 128
    buffer = ReplayBuffer(n, (1,), seed=0)
    buffer.push(np.zeros((n, 1)), np.zeros(n, np.int64), np.arange(n, dtype=np.float32), np.zeros((n, 1)),
                np.zeros(n, bool))
    distinct = np.array([len(np.unique(buffer.sample(b).reward)) for _ in range(2000)])
    expected, _ = fn(n, b)
    assert abs(distinct.mean() - expected) < 5 * distinct.std() / np.sqrt(len(distinct)), (
        f"2,000 minibatches of {b} from {n} transitions hold {distinct.mean():.1f} distinct ones on average, you said "
        f"{expected:.1f} (hint: each slot is missed with probability (1 - 1/n)^b)")


# ----- notebook 05 -----------------------------------------------------------------------------------------------
@grades("Exercise 1 (two TD targets)")
def td_target_by_hand(fn):
    from platoon.madqn import td_target

    rng = np.random.default_rng(0)
    cases = [(5.0, (0.2, 0.5, -0.1, 0.4, 0.0), 0.99, 0.01), (5.0, (0.2, 0.5, -0.1, 0.4, 0.0), 0.99, 1.0)]
    cases += [(float(rng.normal(0, 50)), tuple(rng.normal(size=5)), float(rng.uniform(0.5, 1)), 0.01) for _ in range(3)]
    for reward, q, gamma, scale in cases:
        for terminated in (False, True):
            target = lambda x, q=q: torch.tensor([q], dtype=torch.float32)  # noqa: E731  a stand-in target network
            y = td_target(target, torch.tensor([scale * reward]), torch.zeros(1, 5, 5),
                          torch.tensor([float(terminated)]), gamma)
            close(fn(reward, q, terminated, gamma, scale), float(y[0]),
                  f"y for r={reward:.2f}, terminated={terminated}, γ={gamma:.2f}, reward_scale={scale} (hint: the "
                  "reward is scaled before the target, and a terminal s' has no bootstrap term)", rel=1e-4)


@grades("Exercise 2 (J_E by hand)")
def margin_loss_by_hand(fn):
    from platoon.dqfd import margin_loss

    rng = np.random.default_rng(1)
    for q, margin in [((0.10, 0.30, 0.28, 0.20, 0.05), 0.05), (tuple(rng.normal(size=5)), 0.3)]:
        expected = margin_loss(torch.tensor([list(q)] * 5, dtype=torch.float64), torch.arange(5), margin).numpy()
        close(fn(q, range(5), margin), expected, f"J_E for Q={np.round(q, 2).tolist()}, margin {margin}, each a_E "
              "(hint: max over a of Q(s, a) + l(a_E, a), with l = margin except at a = a_E, minus Q(s, a_E))")


@grades("Exercise 3 (how many target copies)")
def target_copies(fn):
    from platoon import madqn

    fn(15, 7, 100, True)  # a function not written yet stops here, before any training
    copies, real = [], madqn.update_target
    madqn.update_target = lambda q, t: (copies.append(1), real(q, t))
    try:  # a spy on a small real run, as tests/test_madqn.py does with monkeypatch
        for demos, pretrain in ((0, 15), (2, 15)):
            copies.clear()
            cfg = madqn.TrainConfig(episodes=2, warmup_steps=20, batch_size=16, buffer_capacity=1_000, target_period=7,
                                    eval_every=0, checkpoint_every=2, env_config={"duration": 10}, demo_episodes=demos,
                                    demo_pretrain_steps=pretrain)
            steps = sum(r["steps"] for r in madqn.train(cfg, progress=False)["episodes"])
            assert fn(pretrain, 7, steps, demos > 0) == len(copies), (
                f"a run of {steps} env steps, N⁻ = 7, {pretrain if demos else 0} pre-training steps copied ζ⁻ "
                f"{len(copies)} times, you said {fn(pretrain, 7, steps, demos > 0)} (hint: the copy at the start, "
                "the ones during pre-training, then one every N⁻ env steps)")
    finally:
        madqn.update_target = real


@grades("Exercise 4 (counting demonstrations)")
def demo_counts(fn):
    from platoon import dqfd, madqn
    from platoon.scenes import DEFAULT_ENV_CONFIG

    fn(2, 15, 4, 128, 0.5)  # a function not written yet stops here, before the demonstrations are driven
    cfg = madqn.TrainConfig(episodes=1, batch_size=16, demo_episodes=2,
                            env_config={**DEFAULT_ENV_CONFIG, "duration": 15})
    demos = dqfd.demonstrations(cfg)
    got = fn(2, 15, 4, 128, cfg.demo_fraction)
    assert got["transitions"] == len(demos), (f"2 episodes of 15 steps and 4 agents hold {len(demos)} transitions, "
                                              f"you said {got['transitions']}")
    _, is_demo = dqfd.mixed_batch(demos, demos, madqn.TrainConfig(batch_size=128))
    assert (got["demo_rows"], got["replay_rows"]) == (int(is_demo.sum()), int((~is_demo).sum())), (
        f"a 128-row minibatch has {int(is_demo.sum())} demonstration rows (mixed_batch's is_demo), you said "
        f"{got['demo_rows']}")
    draws = fn(100, 100, 4, 128, 0.5, 5000, 20_000, 1000)
    close([draws["pretrain_draws_per_transition"], draws["training_draws_per_transition"]],
          [5000 * 128 / 40_000, (20_000 - 1000) * 64 / 40_000],
          "draws per demonstration transition in pre-training and in training (hint: rows drawn / transitions)")


# ----- notebook 06 -----------------------------------------------------------------------------------------------
EXAMPLES = ([3.0, -1.0, 7.0], [2.0, 4.0, -3.0, 8.0], [1.0, 5.0, 2.0, 9.0, -4.0])


@grades("Exercise 1 (the exact bootstrap)")
def exact_bootstrap_ci(fn):
    for d in EXAMPLES:
        means = np.array([np.mean(t) for t in itertools.product(d, repeat=len(d))])
        expected = (float(np.mean(d)), *np.quantile(means, [0.025, 0.975], method="inverted_cdf"))
        close(fn(d), expected, f"(mean, low, high) of {d} (hint: every one of the n^n index tuples, equally likely)")


@grades("Exercise 2 (how strong is a 3-seed test)")
def sign_flip_p_value(fn):
    from scipy.stats import permutation_test

    for d in EXAMPLES:
        p = permutation_test((np.asarray(d),), np.mean, permutation_type="samples", alternative="greater",
                             n_resamples=10_000).pvalue
        close(fn(d), p, f"the one-sided p-value of mean {np.mean(d):+.2f} over {len(d)} seeds (hint: all 2^n sign "
              "patterns, counting those whose mean is at least the observed one)")


@grades("Exercise 3 (the choice rule)")
def finalist(fn):
    row = lambda cell, low, learned, episodes=200, deviations=3: {  # noqa: E731
        "cell": cell, "vs_constant": (low + 5, low, low + 10), "learned": learned, "episodes": episodes,
        "deviations": deviations}
    cases = [([row("a", 5, False), row("b", 2, True), row("c", 1, True)], "b", "a passing cell beats a higher one"),
             ([row("a", -5, False), row("b", -2, False)], "b", "none passes: the top cell"),
             ([row("a", 3.0, True, 600), row("b", 2.5, True, 200)], "b", "within 1: fewer episodes"),
             ([row("a", 3.0, True, 200, 4), row("b", 2.2, True, 200, 3)], "b", "a tie, then fewer deviations"),
             ([row("a", 3.0, True, 200, 4), row("b", 1.9, True, 200, 3)], "a", "1.1 apart is no tie")]
    for rows, expected, hint in cases:
        got = fn(rows)
        assert got == expected, f"on lower ends {[r['vs_constant'][1] for r in rows]} the rule picks {expected} " \
                                f"({hint}), you picked {got}"


@grades("Exercise 4 (the target by hand)")
def target_by_hand(fn):
    from platoon.evaluation import REFERENCE_POLICIES
    from platoon.study import target_check

    keys = ("mean_return", "collision_rate", "own_lane_overtake_rate", "cohesion", "train_wall_s")
    evals = [dict(zip(keys, v)) for v in ((181.0, 0.06, 0.29, 0.49, 901), (182.0, 0.0, 0.5, 0.6, 1),
                                          (183.0, 0.1, 0.2, 0.3, 1))]
    refs = {p: {"mean_return": 0.0} for p in REFERENCE_POLICIES}
    refs["constant:IDLE"]["mean_return"], refs["scripted"]["mean_return"], refs["two-phase"]["mean_return"] = \
        152.1, 214.2, 182.0
    for density in ("low", "middle", "high"):
        expected, got = target_check(evals, refs, density), fn(evals, refs, density)
        for clause, (value, met) in expected.items():
            assert clause in got, f"the clause {clause!r} is missing"
            close(got[clause][0], value, f"{clause}'s value at {density} density", rel=1e-6)
            assert got[clause][1] == met, f"{clause} at {density} density: met is {met}, you said {got[clause][1]}"


@grades("Exercise 5 (the exploration rule by hand)")
def exploration_score(fn, root):
    import contextlib

    from platoon.exploration import CURRENT, SCREEN_SETTINGS, choose_exploration

    with contextlib.chdir(root):  # the screen's folders are named from the repo's root
        choice = choose_exploration()
    for (setting, algo), c in choice.items():
        for value, score in ((v, s) for v, s in c["scores"].items() if s is not None):
            got = fn(root, SCREEN_SETTINGS[setting][1], "results/exploration", setting, algo, value, CURRENT[algo])
            close(got, score, f"the score of {setting} / {algo} / {value} (hint: per density the mean over seeds of "
                  "learner - best constant, then the mean of the two densities)", rel=1e-9)


# ----- notebook 07 -----------------------------------------------------------------------------------------------
@grades("Exercise 1 (the IQM)")
def iqm(fn):
    from scipy.stats import trim_mean

    rng = np.random.default_rng(2)
    for x in ([5.0, 1.0, 4.0, 100.0, 2.0], *(list(rng.normal(size=n)) for n in (3, 4, 8))):
        close(fn(x), trim_mean(x, 0.25), f"the IQM of {len(x)} scores (hint: cut floor(n/4) from each end)")


@grades("Exercise 2 (the exact bootstrap of the IQM)")
def exact_iqm_ci(fn):
    from scipy.stats import trim_mean

    x = [3.0, 9.0, 1.0, 7.0, 4.0]
    iqms = np.array([trim_mean(t, 0.25) for t in itertools.product(x, repeat=len(x))])
    close(fn(x), np.quantile(iqms, [0.025, 0.975], method="inverted_cdf"), f"the exact 95% CI of the IQM of {x}")


@grades("Exercise 3 (the probability of improvement)")
def probability_of_improvement(fn):
    from scipy.stats import mannwhitneyu

    for x, y in (([1.0, 2.0, 3.0], [2.0, 2.5, 0.5]), ([4.0, 4.0, 1.0, 7.0], [4.0, 2.0, 9.0])):
        expected = mannwhitneyu(x, y).statistic / (len(x) * len(y))
        close(fn(x, y), expected, f"P(X > Y) for x={x}, y={y} (hint: a tie counts one half)")


@grades("Exercise 4 (the last-interval ratio)")
def last_interval_ratio(fn, results):
    from platoon import compare, tables

    groups = tables.finished(compare.comparison("paper-before-screen", out=results))
    for density in ("low", "middle", "high"):
        means = [np.mean([tables.interval_returns(r)[-1] for r in groups[(density, a)]]) for a in ("noisynet", "madqn")]
        close(fn(results, density), [*means, means[0] / means[1]], f"(NoisyNet-MADQN, MADQN, ratio) at {density} "
              "density (hint: per seed the mean over episodes 161-200, then the mean over seeds)", rel=1e-9)
