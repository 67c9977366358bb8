"""Benchmarks: every timing of the project, apart from the concept modules they measure.

`python -m platoon bench noise|env|train` runs one of them:

    noise   reset_noise() + forward, factorised vs independent noise (step 1; the paper's §2.2 reason for
            factorised noise)
    env     env steps/s with the numpy vs highway-env observation, and where a step's time goes (step 3)
    train   Alg. 1's loop vs the same env steps with random actions, with the per-step breakdown; the
            demonstrations and pre-training (step 5b) reported apart (step 5)
    learn   a gradient step's parts, and what torch.compile or fewer tensor operations would save (step 5)
    acting  each agent's own noise sample agent by agent or in one pass: the time of both (step 5)
    planner the look-ahead planner's env steps and seconds per decision and per episode (the ceiling)

These machines are shared and noisy: every figure that is compared is measured inside one run (alternating
where possible), and the minimum or best of several repeats is kept (`bench_noise.best_of`). The timings of step 1
and step 3 live in `platoon.bench_noise` and `platoon.bench_env`; this module holds step 5's and the command line.
No step module holds timing code: `PartTimer` times the parts of `madqn.train` by wrapping the functions it calls.
"""
from __future__ import annotations

import contextlib
import copy
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from platoon import dqfd, madqn, planner
from platoon.bench_env import bench_plain_floats, bench_steps, profile_step
from platoon.bench_noise import best_of, format_table, time_noise
from platoon.cli import Parser, at_least
from platoon.env import ACTIONS, PlatoonOvertakingEnv, make_env, rollout
from platoon.compare import CONFIRMATION_SCENES
from platoon.evaluation import HELD_OUT_SEEDS, REFERENCE_POLICIES, training_seeds
from platoon.madqn import ALGOS, QNetwork, TrainConfig, act, learn, td_target, train
from platoon.noisy import NoisyLinear, reset_noise
from platoon.planner import PlannerBudget
from platoon.replay import Batch
from platoon.scenes import DEFAULT_ENV_CONFIG, DENSITIES
from platoon.scripted import scripted_policy
from platoon.settings import PRESETS, merge


def bench_noise(argv: list[str]) -> int:
    """`python -m platoon bench noise [--repeats R] [--target-ms T] [--threads N] [--seed S]`."""
    parser = Parser(
        prog="python -m platoon bench noise",
        description="time reset_noise() + forward, factorised vs independent noise")
    parser.add_argument("--repeats", type=at_least(1), default=7, help="repeats per measurement; the minimum is kept")
    parser.add_argument("--target-ms", type=float, default=50.0, help="length of one repeat in milliseconds")
    parser.add_argument("--threads", type=at_least(1), default=1, help="torch.set_num_threads during the benchmark")
    parser.add_argument("--seed", type=at_least(0), default=0, help="seed of the layers' parameters and inputs")
    args = parser.parse_args(argv)
    try:
        result = time_noise(repeats=args.repeats, target_s=args.target_ms / 1000, threads=args.threads,
                            seed=args.seed)
    except ValueError as error:
        parser.error(str(error))
    print(f"torch {torch.__version__}, {result['threads']} thread(s), min of {result['repeats']} repeats, "
          "time per call (every layer of the set)")
    print(format_table(result))
    return 0


# ----- step 3: the environment's speed ----------------------------------------------------------------------
def bench_env(argv: list[str] | None = None) -> int:
    """``python -m platoon bench env``: steps/s with the numpy and with highway-env's observation, then with
    on plain floats (AlongXLane's projection, PlatoonRoad's neighbour search) and with highway-env's, each with its
    ratio."""
    parser = Parser(prog="python -m platoon bench env", description=bench_env.__doc__)
    parser.add_argument("--density", default="high", choices=list(DENSITIES))
    parser.add_argument("--steps", type=at_least(1), default=500, help="env steps per measurement")
    parser.add_argument("--repeats", type=at_least(1), default=3,
                        help="alternating measurements of each; the best is kept")
    parser.add_argument("--no-profile", action="store_true", help="skip the breakdown of a step")
    args = parser.parse_args(argv)
    best = {True: 0.0, False: 0.0}
    for _ in range(args.repeats):  # alternate, so both see the same machine load
        for fast in (True, False):
            steps, seconds = bench_steps(fast, args.density, args.steps)
            best[fast] = max(best[fast], steps / seconds)
    print(f"density={args.density}, {args.steps} steps of seeded random actions (a crash starts the next "
          f"episode), best of {args.repeats}")
    print(f"  numpy observation (fast_observation=True):        {best[True]:8.1f} steps/s")
    print(f"  highway-env KinematicObservation (False):          {best[False]:8.1f} steps/s")
    print(f"  speed-up: {best[True] / best[False]:.2f}x")
    floats = {True: 0.0, False: 0.0}
    for _ in range(args.repeats):
        for ours in (True, False):
            steps, seconds = bench_plain_floats(ours, args.density, args.steps)
            floats[ours] = max(floats[ours], steps / seconds)
    print("the default scene (its gap keeping asks for each AV's leader at every simulation step), numpy observation:")
    print(f"  on plain floats (AlongXLane, PlatoonRoad's search):  {floats[True]:8.1f} steps/s")
    print(f"  highway-env's StraightLane and neighbour search:     {floats[False]:8.1f} steps/s")
    print(f"  speed-up: {floats[True] / floats[False]:.2f}x")
    if not args.no_profile:
        print("where the time of a fast step goes (cProfile, cumulative):")
        for part, share in profile_step(args.density, args.steps).items():
            print(f"  {share:6.1%}  {part}")
    return 0


# ----- step 5: what training costs on top of the environment ------------------------------------------------
class PartTimer(contextlib.ContextDecorator):
    """Seconds spent inside some functions while the block runs, by wrapping them where they are looked up; only
    the outermost timed call counts, so a part called inside another (the env steps of an evaluation) is that
    one's time. `parts`: {name: (module or class, attribute)}."""

    def __init__(self, parts: dict[str, tuple[object, str]]):
        self.parts, self.seconds, self._inside = parts, dict.fromkeys(parts, 0.0), False
        self.calls = dict.fromkeys(parts, 0)

    def _timed(self, name: str, fn):
        def timed(*args, **kwargs):
            self.calls[name] += 1
            if self._inside:
                return fn(*args, **kwargs)
            self._inside, start = True, time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start
                self._inside = False
        return timed

    def __enter__(self):
        self._saved = {name: getattr(owner, attr) for name, (owner, attr) in self.parts.items()}
        for name, (owner, attr) in self.parts.items():
            setattr(owner, attr, self._timed(name, self._saved[name]))
        return self

    def __exit__(self, *exc):
        for name, (owner, attr) in self.parts.items():
            setattr(owner, attr, self._saved[name])
        return False


# the parts of `madqn.train`, as it looks them up
TRAIN_PARTS = {"demonstrations": (dqfd, "fill_demonstrations"), "pretrain": (dqfd, "pretrain"),
               "act": (madqn, "act"), "env": (PlatoonOvertakingEnv, "step"), "learn": (madqn, "learn"),
               "diagnostics": (madqn, "q_diagnostics"), "evaluate": (madqn, "evaluate")}


def bench_train(argv: list[str] | None = None) -> int:
    """``python -m platoon bench train``: Alg. 1's loop vs the same env steps with random actions; the
    demonstrations and pre-training (DQfD, step 5b) and the periodic evaluations on lines of their own."""
    parser = Parser(prog="python -m platoon bench train", description=bench_train.__doc__)
    parser.add_argument("--algo", choices=ALGOS, default="noisynet")
    parser.add_argument("--density", choices=list(DENSITIES), default="low")
    parser.add_argument("--episodes", type=at_least(1), default=200)
    parser.add_argument("--preset", choices=list(PRESETS), default="default")
    args = parser.parse_args(argv)
    config = TrainConfig.from_dict(merge(PRESETS[args.preset], {"algo": args.algo, "density": args.density,
                                                                "episodes": args.episodes}))
    start = time.perf_counter()
    with PartTimer(TRAIN_PARTS) as timer:
        result = train(config, out_dir=None, progress=False)
    t_total, sec = time.perf_counter() - start, timer.seconds
    t_loop = t_total - sec["demonstrations"] - sec["pretrain"] - sec["evaluate"]  # Alg. 1's loop alone
    steps = sum(row["steps"] for row in result["episodes"])
    # the same env steps (the same episode seeds, cut where the training episodes ended), random actions
    env, rng = make_env(config.density, **config.env_config), np.random.default_rng(0)
    random_actions = lambda env, obs: rng.integers(0, len(ACTIONS), len(obs))  # noqa: E731
    start = time.perf_counter()
    for seed, length in zip(training_seeds(config.seed, config.episodes), (r["steps"] for r in result["episodes"])):
        while length > 0:  # an episode the random platoon ends early starts again from the same seed
            length -= sum(1 for _ in rollout(env, random_actions, seed, max_steps=length))
    t_env = time.perf_counter() - start
    print(f"{args.algo}, density {args.density}, preset {args.preset}, {args.episodes} episodes = {steps} env steps, "
          f"torch threads {config.torch_threads}")
    print(f"  Alg. 1's loop (act + env + replay + one gradient step per env step): {t_loop:7.1f} s "
          f"({steps / t_loop:6.1f} steps/s)")
    print(f"  the env alone, random actions, the same {steps} steps:                {t_env:7.1f} s "
          f"({steps / t_env:6.1f} steps/s)")
    print(f"  ratio loop / env alone: {t_loop / t_env:.2f}x (target: at most 1.6x)")
    print(f"  before the loop: {config.demo_episodes} demonstration episodes {sec['demonstrations']:.1f} s, "
          f"{config.demo_pretrain_steps if config.demo_episodes else 0} pre-training steps {sec['pretrain']:.1f} s; "
          f"periodic evaluations {sec['evaluate']:.1f} s")
    inside = ("act", "env", "learn", "diagnostics")
    rest = t_loop - sum(sec[k] for k in inside)
    print("  inside the loop, per env step: " + ", ".join(
        f"{k} {v / steps * 1e3:.2f} ms" for k, v in (*((k, sec[k]) for k in inside), ("the rest", rest))))
    return 0


# ----- step 5: acting agent by agent or in one pass ---------------------------------------------------------
def act_agent_by_agent(q_net: QNetwork, obs: np.ndarray, noise: torch.Generator) -> np.ndarray:
    """What `madqn.act` does for NoisyNet in one pass, agent by agent: resample the layers' ε, one forward pass
    each. obs (n_agents, V, 5) -> (n_agents,) int64."""
    x, actions = torch.as_tensor(obs), []
    for i in range(len(obs)):
        reset_noise(q_net, noise)
        actions.append(int(q_net(x[i : i + 1]).argmax()))
    return np.array(actions, dtype=np.int64)


def time_acting(repeats: int = 7, calls: int = 300, seed: int = 0) -> dict:
    """Seconds per call for 4 agents, agent by agent ("loop") and `madqn.act` ("batched"), alternating; min over
    repeats."""
    q_net, noise, config = QNetwork(), torch.Generator().manual_seed(seed), TrainConfig()
    obs = np.random.default_rng(seed).random((4, 5, 5)).astype(np.float32)  # (n_agents, V, 5)
    with torch.no_grad():
        return best_of({"loop": lambda: act_agent_by_agent(q_net, obs, noise),
                        "batched": lambda: act(q_net, obs, config, 0, None, noise)}, repeats, calls)


def bench_acting(argv: list[str] | None = None) -> int:
    """``python -m platoon bench acting``: each agent's own noise sample, agent by agent vs in one pass."""
    parser = Parser(prog="python -m platoon bench acting", description=bench_acting.__doc__)
    parser.parse_args(argv)
    torch.set_num_threads(1)
    seconds = time_acting()
    print("acting for 4 agents, NoisyNet, 1 thread, min of 7 x 300 calls, alternating:")
    for variant, value in seconds.items():
        print(f"  {variant:8s} {value * 1e3:6.3f} ms")
    print(f"  loop / batched: {seconds['loop'] / seconds['batched']:.1f}x")
    return 0


# ----- step 5: where a gradient step's time goes, and what would cut it --------------------------------------
class IdentityNoisyLinear(NoisyLinear):
    """Factorised noise without the q x p matrix: keeps a = f(ε_in), b = f(ε_out) and computes
    (μ_w + σ_w ⊙ b aᵀ) x + μ_b + σ_b ⊙ b = μ_w x + μ_b + b ⊙ (σ_w (a ⊙ x) + σ_b): fewer operations per draw."""

    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        with torch.no_grad():
            eps = torch.randn(self.in_features + self.out_features, generator=generator)  # (p + q,) one draw
            self.ab = eps.sign() * eps.abs().sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.ab[: self.in_features], self.ab[self.in_features:]
        return F.linear(x, self.weight_mu, self.bias_mu) + b * F.linear(a * x, self.weight_sigma, self.bias_sigma)


def _min_ms(fn, calls: int, repeats: int) -> float:
    """Milliseconds per call of `fn`, the min over `repeats` of `calls` calls (`best_of`)."""
    return best_of({"fn": fn}, repeats, calls)["fn"] * 1e3


def time_learn(calls: int = 200, repeats: int = 5, compile_: bool = True, seed: int = 0) -> dict:
    """Milliseconds per gradient step (batch 128, NoisyNet): the parts of `learn`, and variants of it."""
    torch.manual_seed(seed)
    config = TrainConfig()
    b = config.batch_size
    batch = Batch(torch.rand(b, 5, 5), torch.randint(0, 5, (b,)), torch.rand(b), torch.rand(b, 5, 5),
                  torch.zeros(b))
    noise = torch.Generator().manual_seed(seed)

    def nets(layer=NoisyLinear):
        """An online network (its noisy layers of type `layer`, same μ and σ), a copy as target, fused Adam."""
        q_net = QNetwork()
        for name, old in list(q_net.named_children()):
            new = layer(old.in_features, old.out_features, config.sigma0)
            new.load_state_dict(old.state_dict(), strict=False)
            setattr(q_net, name, new)
        return q_net, copy.deepcopy(q_net), torch.optim.Adam(q_net.parameters(), lr=config.lr, fused=True)

    q_net, target_net, optimizer = nets()
    ms = {"learn (eager, as trained)": _min_ms(lambda: learn(q_net, target_net, optimizer, batch, config, noise),
                                                calls, repeats)}

    def online_backward():
        q = q_net(batch.obs).gather(1, batch.action[:, None]).squeeze(1)
        optimizer.zero_grad()
        F.mse_loss(q, batch.reward).backward()

    parts = {
        "  noise for both networks": lambda: (reset_noise(q_net, noise), reset_noise(target_net, noise)),
        "  target forward (TD target)": lambda: td_target(target_net, batch.reward, batch.next_obs,
                                                           batch.terminated, config.gamma),
        "  online forward + backward": online_backward,
        "  gradient clipping": lambda: torch.nn.utils.clip_grad_norm_(q_net.parameters(), config.grad_clip),
        "  fused Adam step": optimizer.step,
    }
    ms |= {name: _min_ms(fn, calls, repeats) for name, fn in parts.items()}
    q_id, t_id, opt_id = nets(IdentityNoisyLinear)
    ms["variant: factorised identity, no q x p noise matrix"] = _min_ms(
        lambda: learn(q_id, t_id, opt_id, batch, config, noise), calls, repeats)
    q_f, t_f, opt_f = nets()
    params, buffers = dict(q_f.named_parameters()), dict(q_f.named_buffers())

    def loss_of(params, y):  # Eq. 8 as a function of the parameters, for torch.func
        q = torch.func.functional_call(q_f, (params, buffers), (batch.obs,))
        return F.mse_loss(q.gather(1, batch.action[:, None]).squeeze(1), y)

    grad_and_loss = torch.func.grad_and_value(loss_of)

    def learn_func():
        reset_noise(q_f, noise)
        reset_noise(t_f, noise)
        y = td_target(t_f, batch.reward * config.reward_scale, batch.next_obs, batch.terminated, config.gamma)
        grads, loss = grad_and_loss(params, y)
        for name, p in params.items():
            p.grad = grads[name]
        torch.nn.utils.clip_grad_norm_(q_f.parameters(), config.grad_clip)
        opt_f.step()
        return loss.item()

    ms["variant: torch.func.grad_and_value instead of backward"] = _min_ms(learn_func, calls, repeats)
    compile_s = None
    if compile_:
        q_c, t_c, opt_c = nets()
        compiled_q, compiled_t = torch.compile(q_c), torch.compile(t_c)
        start = time.perf_counter()
        for _ in range(3):  # the first calls compile the forward and backward graphs
            madqn.learn(compiled_q, compiled_t, opt_c, batch, config, noise)
        compile_s = time.perf_counter() - start
        ms["variant: torch.compile of both networks"] = _min_ms(
            lambda: madqn.learn(compiled_q, compiled_t, opt_c, batch, config, noise), calls, repeats)
    return {"ms": ms, "compile_s": compile_s}


def bench_learn(argv: list[str] | None = None) -> int:
    """``python -m platoon bench learn``: a gradient step's parts, and what torch.compile or fewer ops would save."""
    parser = Parser(prog="python -m platoon bench learn", description=bench_learn.__doc__)
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile (it takes ~30 s to compile)")
    parser.add_argument("--steps", type=at_least(1), default=12_700, help="gradient steps of a run, for the break-even")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = time_learn(compile_=not args.no_compile)
    ms = result["ms"]
    print("one gradient step, NoisyNet, batch 128, 1 thread, min of 5 x 200 calls:")
    for name, value in ms.items():
        print(f"  {name:55s} {value:6.3f} ms")
    if result["compile_s"] is not None:
        saved = (ms["learn (eager, as trained)"] - ms["variant: torch.compile of both networks"]) * args.steps / 1e3
        print(f"  torch.compile: {result['compile_s']:.1f} s to compile; over a {args.steps:,}-step run it "
              f"{'saves' if saved > result['compile_s'] else 'loses'} {abs(saved - result['compile_s']):.1f} s net")
    return 0


# ----- the ceiling: what the look-ahead planner costs ----------------------------------------------------------
def bench_planner(argv: list[str] | None = None) -> int:
    """``python -m platoon bench planner``: the look-ahead planner's env steps and seconds per decision and per
    episode, in the default scene, against the scripted platoon's episode on the same seed, and what a report's
    planner rows and its reference platoons take at that rate."""
    parser = Parser(prog="python -m platoon bench planner", description=bench_planner.__doc__)
    parser.add_argument("--density", choices=list(DENSITIES), default="high")
    parser.add_argument("--horizon", type=at_least(1), default=PlannerBudget().horizon)
    parser.add_argument("--seed", type=at_least(0), default=300, help="the env seed of the episode")
    parser.add_argument("--decisions", type=at_least(1), default=100, help="decisions played (100: a whole episode)")
    args = parser.parse_args(argv)
    budget = PlannerBudget(horizon=args.horizon)
    env = make_env(args.density, **DEFAULT_ENV_CONFIG)
    start = time.perf_counter()
    with PartTimer({"plan": (planner, "plan"), "env": (PlatoonOvertakingEnv, "step")}) as timer:
        played = list(rollout(env, planner.planner_policy(budget), args.seed, max_steps=args.decisions))
    seconds, decisions = time.perf_counter() - start, len(played)
    steps = timer.calls["env"]  # the planner's simulated steps and the episode's own
    print(f"planner, horizon {budget.horizon}, {args.density} density, env seed {args.seed}: {decisions} decisions "
          f"({'crashed' if played[-1].info['crashed'] else 'no crash'}), return {sum(s.reward for s in played):.1f}")
    print(f"  {steps / decisions:7.1f} env steps and {seconds / decisions:6.3f} s per decision; "
          f"{steps:,} env steps, {seconds:.1f} s for the {decisions} decisions")
    episode = 100 * seconds / decisions  # [s] a whole episode (100 decisions) at this rate
    start = time.perf_counter()
    list(rollout(env, scripted_policy, args.seed, max_steps=args.decisions))
    reference = 100 * (time.perf_counter() - start) / decisions  # [s] the scripted platoon's episode
    print(f"  a whole episode (100 decisions) at this rate: {episode / 60:.1f} min; the scripted platoon's on the same "
          f"seed: {reference:.2f} s (a planner episode costs {episode / reference:.0f} of those)")
    # a confirmation's report: every density's held-out scenes, shielded and unshielded; the budget check: the
    # screen's scenes at the budget and at twice its horizon (about 1 + 2 episodes' cost)
    scenes, n = len(CONFIRMATION_SCENES), len(DENSITIES)
    rows, check, refs = n * scenes * 2, n * len(HELD_OUT_SEEDS) * 3, len(REFERENCE_POLICIES) * n * scenes * 2
    print(f"  at this density's rate, on one core: a report's planner rows ({rows} episodes) "
          f"{rows * episode / 3600:.1f} h, its budget check {check * episode / 3600:.1f} h; its "
          f"{len(REFERENCE_POLICIES)} reference platoons ({refs} episodes) {refs * reference / 60:.1f} min")
    # the same first decisions planned afresh, every rollout anew (an empty `kept` each decision)
    first = min(decisions, 10)
    timed = {}
    for name, policy in (("reused", planner.planner_policy(budget)), ("afresh", lambda e, o: planner.plan(e, budget))):
        start = time.perf_counter()
        list(rollout(env, policy, args.seed, max_steps=first))
        timed[name] = (time.perf_counter() - start) / first
    print(f"  the first {first} decisions with the chosen action's rollouts reused: {timed['reused']:.3f} s each; "
          f"planned afresh: {timed['afresh']:.3f} s each ({timed['afresh'] / timed['reused']:.2f}x)")
    return 0


BENCHES = {"noise": bench_noise, "env": bench_env, "train": bench_train, "acting": bench_acting, "learn": bench_learn,
           "planner": bench_planner}


def main(argv: list[str] | None = None) -> int:
    """`python -m platoon bench noise|env|train [options]`."""
    argv = list(argv or [])
    if not argv or argv[0] not in BENCHES:
        got = repr(argv[0]) if argv else "nothing"
        print(f"bench needs one of {', '.join(sorted(BENCHES))}; got {got}", file=sys.stderr)
        return 2
    return int(BENCHES[argv[0]](argv[1:]) or 0)
