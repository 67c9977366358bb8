"""Step 5, a run's settings: every `TrainConfig` field checked, the named presets, and configs saved by older code.

`madqn.TrainConfig` calls `check_config` when it is made, so a bad value is one line before anything runs; the
sweep runner (step 6) and the comparison (step 7) start from the named settings (`PRESETS`) and `merge` a cell's
values on top. A config saved by older code is read as today's fields (`with_defaults`); a run of a variant the
code no longer has (`REMOVED`) is read, never trained.
"""
from __future__ import annotations

import math

from platoon.evaluation import DEMO_SEED_OFFSET, training_seeds
from platoon.scenes import DEFAULT_ENV_CONFIG, DENSITIES, PAPER_ENV_CONFIG, unshielded

SEED_STRIDE = 10_000  # env seeds between two training seeds' first episodes (`evaluation.training_seeds`)
MAX_SEED = 2**31  # training and env seeds are below it
MAX_BUFFER = 10_000_000  # agent transitions; a 10^4-episode run of 4 AVs makes at most 4 x 10^6


def as_type(name: str, value, kind: str):
    """`value` as a field's type ("int", "float", "str", "bool", "dict", "tuple[int, ...]"), or ValueError naming the
    field and what is valid: a bool is no number, an int-valued float (1e3) is an int, a float must be finite."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == "int" and number and math.isfinite(value) and value == int(value):
        return int(value)
    if kind == "float" and number and math.isfinite(value):
        return float(value)
    if kind == "str" and isinstance(value, str) or kind == "dict" and isinstance(value, dict) or \
            kind == "bool" and isinstance(value, bool):
        return value
    if kind.startswith("tuple") and isinstance(value, (list, tuple)):
        return tuple(as_type(f"{name}[{i}]", v, "int") for i, v in enumerate(value))
    valid = {"int": "a whole number", "float": "a finite number", "str": "a string", "bool": "true or false",
             "dict": "a JSON object of platoon.env keys such as {\"duration\": 20}"}.get(
        kind, "a list of whole numbers such as [100, 101]")
    raise ValueError(f"{name} must be {valid}, got {value!r}")


def check_config(c, algos: tuple[str, ...]) -> None:
    """A `madqn.TrainConfig` (a dataclass) checked in place: each field made its declared type (`as_type`), then
    every range; ValueError with the first thing wrong, in one line that says what is valid."""
    from dataclasses import fields

    for f in fields(c):  # types first: a JSON value of the wrong type is named, with what is valid
        setattr(c, f.name, as_type(f.name, getattr(c, f.name), f.type))
    positive = ("episodes", "lr", "batch_size", "target_period", "eps_decay_episodes", "reward_scale", "grad_clip",
                "checkpoint_every", "torch_threads")
    at_least_0 = ("warmup_steps", "sigma0", "eval_every", "demo_pretrain_steps", "demo_margin", "veto_penalty",
                  "gap_keeping_penalty", "unshielded_episodes")
    checks = [  # (ok, what is wrong), in order
        (c.algo in algos, f"algo must be one of {algos}, got {c.algo!r}"),
        (c.density in DENSITIES, f"density must be one of {list(DENSITIES)}, got {c.density!r}"),
        *((getattr(c, k) > 0, f"{k} must be > 0, got {getattr(c, k)}") for k in positive),
        *((getattr(c, k) >= 0, f"{k} must be >= 0, got {getattr(c, k)}") for k in at_least_0),
        (0 <= c.seed < MAX_SEED, f"seed must be in [0, {MAX_SEED}), got {c.seed}"),
        (c.episodes <= SEED_STRIDE, f"episodes must be <= {SEED_STRIDE} (a training seed's env seeds end where the "
                                    f"next seed's begin), got {c.episodes}"),
        (0 < c.gamma <= 1, f"gamma must be in (0, 1], got {c.gamma}"),
        (c.buffer_capacity <= MAX_BUFFER, f"buffer_capacity must be <= {MAX_BUFFER:_} agent transitions (about "
                                          f"2 GB), got {c.buffer_capacity:_}"),
        (c.batch_size <= c.buffer_capacity,
         f"batch_size ({c.batch_size}) must not exceed buffer_capacity ({c.buffer_capacity})"),
        (c.torch_threads <= 256, f"torch_threads must be in [1, 256], got {c.torch_threads}"),
        (0 <= c.eps_end <= c.eps_start <= 1, f"need 0 <= eps_end <= eps_start <= 1, got {c.eps_end}, {c.eps_start}"),
        (0 <= c.demo_episodes <= DEMO_SEED_OFFSET,
         f"demo_episodes must be in [0, {DEMO_SEED_OFFSET}], got {c.demo_episodes}"),
        (c.demo_episodes == 0 or c.episodes <= DEMO_SEED_OFFSET,
         f"with demonstrations, episodes must be <= {DEMO_SEED_OFFSET} (their env seeds follow the training "
         f"episodes'), got {c.episodes}"),
        (0 < c.demo_fraction < 1, f"demo_fraction must be in (0, 1), got {c.demo_fraction}"),
        (c.demo_teacher in ("scripted", "planner"),
         f"demo_teacher must be scripted or planner, got {c.demo_teacher!r}"),
        (c.unshielded_episodes <= c.episodes,
         f"unshielded_episodes must be at most episodes ({c.episodes}), got {c.unshielded_episodes}"),
        (c.unshielded_episodes == 0 or unshielded(c.env_config) is not None,
         "unshielded_episodes takes the safety layers off, but env_config has none on (safety_supervisor, "
         "av_gap_keeping)"),
        (len(c.eval_seeds) > 0, "eval_seeds must be a non-empty list of env seeds, e.g. [100, 101]"),
        (all(0 <= s < MAX_SEED for s in c.eval_seeds), f"eval_seeds must be env seeds in [0, {MAX_SEED})"),
        (not any(s in training_seeds(c.seed, c.episodes) for s in c.eval_seeds),
         "eval_seeds overlap the training episodes' seeds"),
    ]
    failed = [message for ok, message in checks if not ok]
    if failed:
        raise ValueError(failed[0])


# Named settings, as TrainConfig fields on top of the defaults. "paper": the paper-literal setting (its scene, the
# literal r_h, no AV safety layer, no demonstrations), spelled out so that it stays reproducible when defaults
# change. "dqfd-20": the default of step 6's first choice (20 demonstration episodes, a quarter of each minibatch).
# "<setting>-before-screen": a setting with the exploration it had before step 6's exploration screen chose (σ0 0.5,
# ε 1 -> 0.05 over 100 episodes), the settings of the earlier comparison kept as its record. "paper" explores as
# step 6's exploration screen chose for it (results/exploration/summary.md): σ0 0.05, ε 1 -> 0.1 over 100 episodes.
# "dqfd-20" ran before that screen too, so it keeps BEFORE_SCREEN whatever TrainConfig's exploration is.
# "default-before-shield": the default before step 6's safety screen chose (the layers correct, nothing teaches;
# the exploration screen's σ0 and ε, the same values it chose for "paper"), its first confirmation's record.
# Every setting but the default spells out the shield's fields (NO_TEACHING), which the safety screen chose for
# the default only.
NO_TEACHING = {"store_proposed": False, "veto_penalty": 0.0, "gap_keeping_penalty": 0.0, "unshielded_episodes": 0}
BEFORE_SCREEN = {"sigma0": 0.5, "eps_end": 0.05, "eps_decay_episodes": 100, **NO_TEACHING}
PAPER = {"episodes": 200, "demo_episodes": 0, "env_config": PAPER_ENV_CONFIG, **NO_TEACHING}
PAPER_EXPLORATION = {"sigma0": 0.05, "eps_end": 0.1, "eps_decay_episodes": 100}

PRESETS = {
    "default": {},
    "paper": {**PAPER, **PAPER_EXPLORATION},
    "paper-before-screen": {**PAPER, **BEFORE_SCREEN},
    "default-before-screen": dict(BEFORE_SCREEN),
    "dqfd-20": {"demo_episodes": 20, "demo_fraction": 0.25, **BEFORE_SCREEN},
    "default-before-shield": {**PAPER_EXPLORATION, **NO_TEACHING},
}


def merge(values: dict, overrides: dict | None) -> dict:
    """`values` updated by `overrides`; nested dicts (env_config, its reward) merge key by key. A missing
    env_config in `values` stands for the default, DEFAULT_ENV_CONFIG."""
    def deep(base: dict, new: dict) -> dict:
        return {**base, **{k: deep(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
                           for k, v in new.items()}}

    values = {**values}
    if overrides and "env_config" in overrides:
        values.setdefault("env_config", DEFAULT_ENV_CONFIG)
    return deep(values, overrides or {})



# Fields older configs lack, and what their absence meant: DQfD was off before it became the default, and the
# shield taught nothing before its fields existed.
ABSENT_MEANS = {"demo_episodes": 0, **NO_TEACHING}
# Fields older configs may hold that TrainConfig no longer has (step 6's screen showed none of these variants
# helps), each with the value that is today's only behaviour. A run with another value is read, never trained.
REMOVED = {"optimizer": "adam", "per_agent_noise": "batched", "noise_hold": 1, "double": False, "dueling": False,
           "loss": "mse", "network": "fig3", "eps_decay_steps": 0}


def removed_variants(values: dict) -> dict:
    """The removed fields a saved config sets to something other than today's behaviour ({} for most runs)."""
    return {k: v for k, v in values.items() if k in REMOVED and v != REMOVED[k]}


def with_defaults(values: dict, defaults: dict) -> dict:
    """A saved config (config.json, a checkpoint's) as today's fields: the fields added since it was written
    filled in with what they meant then (ABSENT_MEANS, else `defaults`), the removed ones dropped."""
    merged = {**defaults, **ABSENT_MEANS, **values}
    return {k: v for k, v in merged.items() if k not in REMOVED}
