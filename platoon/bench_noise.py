"""Benchmark of step 1: is factorised noise cheaper to generate than independent noise? (paper §2.2)

`time_noise` times reset_noise() alone and reset_noise() + forward for the Q-network's layers and a wide one, both
kinds of noise taking turns within every repeat, so a burst of load on a shared machine hits both; the minimum
over repeats is kept (`best_of`, on `torch.utils.benchmark`). `python -m platoon bench noise` prints the table;
notebook 01 imports this module alone.
"""
from __future__ import annotations

import functools
import math

import torch
from torch.utils import benchmark

from platoon.noisy import NoisyLinear, _check_size

# The Q-network of Fig. 3 (docs/paper.md §2) with V = 5 observed vehicles: presence, position and velocity
# branches, the 128-unit layer and the 5 Q-values, as (in_features, out_features).
QNET_LAYERS = ((5, 64), (10, 64), (10, 64), (192, 128), (128, 5))
WIDE_LAYERS = ((512, 512),)
BENCH_BATCHES = (1, 4, 128)  # acting with 1 agent, acting with 4 agents, a training minibatch


def best_of(fns: dict, repeats: int, number: int | dict) -> dict:
    """Min over `repeats` of the mean seconds of one call of each fn, timed `number` calls at a time (an int, or
    one per fn); the functions take turns within every repeat. Timed by `torch.utils.benchmark.Timer` at the
    current torch thread count."""
    timers = {key: benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
              for key, fn in fns.items()}
    numbers = number if isinstance(number, dict) else dict.fromkeys(fns, number)
    best = dict.fromkeys(fns, math.inf)
    for _ in range(repeats):
        for key, timer in timers.items():
            best[key] = min(best[key], timer.timeit(numbers[key]).mean)
    return best


@torch.no_grad()
def _reset_and_forward(layers: list[NoisyLinear], inputs: list[torch.Tensor], forward: bool) -> None:
    """One timed step: resample every layer, and run it on its input when `forward`."""
    for layer, x in zip(layers, inputs):
        layer.reset_noise()
        if forward:
            layer(x)


def _seconds_per_call(fns: dict, repeats: int, target_s: float) -> dict:
    """`best_of` with as many calls per repeat as fill about `target_s` seconds (from 3 trial calls of each)."""
    numbers = {key: max(1, int(target_s / max(best_of({key: fn}, 1, 3)[key], 1e-9))) for key, fn in fns.items()}
    return best_of(fns, repeats, numbers)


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
