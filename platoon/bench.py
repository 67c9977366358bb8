"""Benchmarks: every timing of the project, apart from the concept modules they measure.

`python -m platoon bench noise|env|train` runs one of them:

    noise   reset_noise() + forward, factorised vs independent noise (step 1; the paper's §2.2 reason for
            factorised noise)
    env     env steps/s with the numpy vs highway-env observation, and where a step's time goes (step 3)
    train   Alg. 1's loop vs the same env steps with random actions, with the per-step breakdown; the
            demonstrations and pre-training (step 5b) reported apart (step 5)
    learn   a gradient step's parts, and what torch.compile or fewer tensor operations would save (step 5)
    acting  each agent's own noise sample agent by agent or in one pass: the time of both (step 5)

These machines are shared and noisy: every figure that is compared is measured inside one run (alternating
where possible), and the minimum or best of several repeats is kept.
"""
from __future__ import annotations

import copy
import cProfile
import functools
import math
import pstats
import sys
import time
import timeit

import numpy as np
import torch
import torch.nn.functional as F
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from platoon.cli import Parser, at_least
from platoon.env import ACTIONS, DENSITIES, FastKinematicObservation, PlatoonOvertakingEnv, make_env
from platoon.evaluation import training_seeds
from platoon.madqn import ALGOS, QNetwork, TrainConfig, act, learn, td_target, train
from platoon.runs import PRESETS, merge
from platoon.noisy import NoisyLinear, _check_size, reset_noise
from platoon.replay import Batch


# ----- step 1: is factorised noise cheaper to generate? (§2.2) ----------------------------------------------
# The Q-network of Fig. 3 (docs/paper.md §2) with V = 5 observed vehicles: presence, position and velocity
# branches, the 128-unit layer and the 5 Q-values, as (in_features, out_features).
QNET_LAYERS = ((5, 64), (10, 64), (10, 64), (192, 128), (128, 5))
WIDE_LAYERS = ((512, 512),)
BENCH_BATCHES = (1, 4, 128)  # acting with 1 agent, acting with 4 agents, a training minibatch


@torch.no_grad()
def _reset_and_forward(layers: list[NoisyLinear], inputs: list[torch.Tensor], forward: bool) -> None:
    """One timed step: resample every layer, and run it on its input when `forward`."""
    for layer, x in zip(layers, inputs):
        layer.reset_noise()
        if forward:
            layer(x)


def _seconds_per_call(fns: dict, repeats: int, target_s: float) -> dict:
    """Min over `repeats` of the mean time of one call of each fn; one repeat runs about `target_s` seconds.

    The functions take turns within every repeat, so a burst of load on a shared machine hits all of them.
    """
    timers = {key: timeit.Timer(fn) for key, fn in fns.items()}
    numbers = {key: max(1, int(target_s / max(min(t.repeat(repeat=3, number=1)), 1e-9)))
               for key, t in timers.items()}
    best = {key: math.inf for key in fns}
    for _ in range(repeats):
        for key, timer in timers.items():
            best[key] = min(best[key], timer.timeit(number=numbers[key]) / numbers[key])
    return best


def _time_layer_set(name: str, sizes, batches, repeats: int, target_s: float) -> list[dict]:
    """The rows of time_noise() for one set of layers: reset_noise only, then reset + forward per batch."""
    nets = {fact: [NoisyLinear(p, q, factorised=fact) for p, q in sizes] for fact in (True, False)}
    rows = []
    for batch in [None, *batches]:
        inputs = [torch.randn(batch or 1, p) for p, _ in sizes]  # (batch, p) per layer
        forward = batch is not None
        steps = {fact: functools.partial(_reset_and_forward, layers, inputs, forward)
                 for fact, layers in nets.items()}
        seconds = _seconds_per_call(steps, repeats, target_s)
        rows.append(dict(layers=name, batch=batch, factorised_s=seconds[True],
                         independent_s=seconds[False], ratio=seconds[False] / seconds[True]))
    return rows


def time_noise(layer_sets: dict | None = None, batches=BENCH_BATCHES, repeats: int = 5,
               target_s: float = 0.02, threads: int = 1, seed: int = 0) -> dict:
    """Time reset_noise() alone and reset_noise() + forward, factorised vs independent noise.

    layer_sets: name -> sequence of (in_features, out_features); every layer is reset and run on its own input
    (batch, in_features), as the branches of the Q-network are. Timed in training mode under torch.no_grad(),
    with torch.set_num_threads(threads) for the duration of the call (restored afterwards).
    Returns {"threads", "repeats", "rows": [{"layers", "batch" (None: reset_noise only), "factorised_s",
    "independent_s", "ratio" (independent / factorised)}]}.
    """
    if layer_sets is None:
        layer_sets = {"Q-network (5 layers)": QNET_LAYERS, "512x512": WIDE_LAYERS}
    for name, value in (("repeats", repeats), ("threads", threads)):
        _check_size(name, value)
    if not target_s > 0:
        raise ValueError(f"target_s must be > 0 seconds, got {target_s!r}")
    batches = [_check_size("batch", b) for b in batches]
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.random.fork_rng(devices=[]):  # seeds torch's global generator, restores it afterwards
            torch.manual_seed(seed)
            rows = [row for name, sizes in layer_sets.items()
                    for row in _time_layer_set(name, sizes, batches, repeats, target_s)]
    finally:
        torch.set_num_threads(previous_threads)
    return dict(threads=threads, repeats=repeats, rows=rows)


def format_table(result: dict) -> str:
    """The rows of time_noise() as an aligned text table, times in microseconds."""
    header = ("layers", "batch", "timed", "factorised µs", "independent µs", "indep/fact")
    lines = [(r["layers"], "-" if r["batch"] is None else str(r["batch"]),
              "reset_noise" if r["batch"] is None else "reset+forward",
              f"{r['factorised_s'] * 1e6:.1f}", f"{r['independent_s'] * 1e6:.1f}", f"{r['ratio']:.2f}")
             for r in result["rows"]]
    widths = [max(len(row[i]) for row in [header, *lines]) for i in range(len(header))]

    def fmt(row):  # text columns left-aligned, numbers right-aligned
        return "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))

    return "\n".join([fmt(header), "  ".join("-" * w for w in widths), *map(fmt, lines)])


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
def bench_steps(fast_observation: bool, density: str = "high", steps: int = 300, seed: int = 0) -> tuple[int, float]:
    """(env steps, seconds) of ``steps`` steps with seeded random actions; a crash starts the next seeded episode."""
    env = make_env(density, fast_observation=fast_observation)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, len(ACTIONS), size=(steps, env.config["controlled_vehicles"]))
    episode, start = seed, time.perf_counter()
    env.reset(seed=episode)
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            episode += 1
            env.reset(seed=episode)
    return steps, time.perf_counter() - start


def profile_step(density: str = "high", steps: int = 300, seed: int = 0) -> dict[str, float]:
    """Share of a fast-observation step spent in each part (cProfile cumulative times)."""
    profiler = cProfile.Profile()
    profiler.enable()
    bench_steps(True, density, steps, seed)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # {(file, line, name): (calls, prim. calls, own time, cum. time, callers)}

    def cum(function) -> float:
        code = function.__code__
        return stats.get((code.co_filename, code.co_firstlineno, code.co_name), (0, 0, 0, 0.0))[3]

    total = cum(PlatoonOvertakingEnv.step)
    parts = {
        "vehicle kinematics (Vehicle.step)": cum(Vehicle.step),
        "driver models (Road.act: IDM/MOBIL, MDPVehicle)": cum(Road.act),
        "collision checks (handle_collisions)": cum(RoadObject.handle_collisions),
        "observation (FastKinematicObservation)": cum(FastKinematicObservation.observe),
        "reward terms + info": cum(PlatoonOvertakingEnv._reward) + cum(PlatoonOvertakingEnv._info),
    }
    parts["the rest (step loop, action check, numpy glue)"] = total - sum(parts.values())
    return {k: v / total for k, v in parts.items()}


def bench_env(argv: list[str] | None = None) -> int:
    """``python -m platoon bench env``: steps/s with the numpy and with highway-env's observation, and the ratio."""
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
    if not args.no_profile:
        print("where the time of a fast step goes (cProfile, cumulative):")
        for part, share in profile_step(args.density, args.steps).items():
            print(f"  {share:6.1%}  {part}")
    return 0


# ----- step 5: what training costs on top of the environment ------------------------------------------------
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
    result = train(config, out_dir=None, progress=False)
    t_total = time.perf_counter() - start
    sec = result["seconds"]
    t_loop = t_total - sec["demonstrations"] - sec["pretrain"] - sec["evaluate"]  # Alg. 1's loop alone
    steps = sum(row["steps"] for row in result["episodes"])
    # the same env steps (the same episode seeds, cut where the training episodes ended), random actions
    env, rng = make_env(config.density, **config.env_config), np.random.default_rng(0)
    start = time.perf_counter()
    for seed, length in zip(training_seeds(config.seed, config.episodes), (r["steps"] for r in result["episodes"])):
        env.reset(seed=seed)
        for _ in range(length):
            _, _, terminated, truncated, _ = env.step(rng.integers(0, len(ACTIONS), env.config["controlled_vehicles"]))
            if terminated or truncated:
                env.reset(seed=seed)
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
    rest = t_loop - sum(sec[k] for k in ("act", "env", "learn", "diagnostics"))
    print("  inside the loop, per env step: " + ", ".join(
        f"{k} {v / steps * 1e3:.2f} ms" for k, v in (*((k, sec[k]) for k in ("act", "env", "learn", "diagnostics")),
                                                     ("the rest", rest))))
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
    variants = {"loop": lambda: act_agent_by_agent(q_net, obs, noise),
                "batched": lambda: act(q_net, obs, config, 0, None, noise)}
    best = dict.fromkeys(variants, math.inf)
    with torch.no_grad():
        for _ in range(repeats):
            for variant, fn in variants.items():
                start = time.perf_counter()
                for _ in range(calls):
                    fn()
                best[variant] = min(best[variant], (time.perf_counter() - start) / calls)
    return best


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
    for _ in range(10):
        fn()
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return best * 1e3


def time_learn(calls: int = 200, repeats: int = 5, compile_: bool = True, seed: int = 0) -> dict:
    """Milliseconds per gradient step (batch 128, NoisyNet): the parts of `learn`, and variants of it."""
    import platoon.madqn as madqn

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


BENCHES = {"noise": bench_noise, "env": bench_env, "train": bench_train, "acting": bench_acting, "learn": bench_learn}


def main(argv: list[str] | None = None) -> int:
    """`python -m platoon bench noise|env|train [options]`."""
    argv = list(argv or [])
    if not argv or argv[0] not in BENCHES:
        got = repr(argv[0]) if argv else "nothing"
        print(f"bench needs one of {', '.join(sorted(BENCHES))}; got {got}", file=sys.stderr)
        return 2
    return int(BENCHES[argv[0]](argv[1:]) or 0)
