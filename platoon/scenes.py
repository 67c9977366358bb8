"""Step 3, the scenes: Table 1's densities, the two named scenes, and what each env key may hold (paper §4).

``make_env``'s own defaults (``default_config``) are the paper's scene. Two named scenes go on top of them,
the one source of truth for training (step 5's ``TrainConfig.env_config``, ``--preset``) and the PettingZoo
wrapper: ``DEFAULT_ENV_CONFIG``, the project's default scene (docs/deviations.md, deviation 17: HDVs at 15-20 m/s,
below the AVs' slowest speed; the AVs' gap keeping; [chen2021]'s penalty-only r_h), and ``PAPER_ENV_CONFIG``, the
paper's scene spelled out so that it stays reproducible if make_env's defaults change. ``scene_config(preset, **keys)``
gives one of them (by name, in ``SCENES``) with more keys on top.
Every value of the env's own keys is checked when the env is configured (`check_config`): a wrong type or a value
out of range is one line naming the key and what it accepts.
"""
from __future__ import annotations

import copy
import math

import numpy as np

DENSITIES = {"low": (1, 2), "middle": (2, 3), "high": (3, 4)}  # Table 1: HDV count range per density
# The named scenes: keys on top of make_env's own defaults, which are the paper's (module docstring).
# The project's scene and reward, training's default (chosen by step 6's study; docs/deviations.md 17, 27, 29): HDVs
# slower than the AVs' slowest speed, AVs that keep a gap to the vehicle ahead, [chen2021]'s penalty-only r_h, the
# AVs flagged in the observation and the lateral safety supervisor.
DEFAULT_ENV_CONFIG = {"hdv_target_speed": [15.0, 20.0], "av_gap_keeping": True, "reward": {"penalty_only": True},
                      "av_flags": True, "safety_supervisor": True}
# The paper-literal scene: its HDV speeds, no AV safety layer, the literal r_h (the preset "paper").
PAPER_ENV_CONFIG = {"hdv_target_speed": [20.0, 25.0], "av_gap_keeping": False, "reward": {"penalty_only": False}}
SCENES = {"default": DEFAULT_ENV_CONFIG, "paper": PAPER_ENV_CONFIG}
SAFETY_LAYERS_OFF = {"safety_supervisor": False, "av_gap_keeping": False}  # the unshielded scene's keys
# What each key of this env accepts (`check_config`): (kind, low, high); ranges are [low, high], a pair is [lo, hi].
INT, NUMBER, PAIR, BOOL = "a whole number", "a finite number", "a pair [low, high] of finite numbers", "true or false"
CONFIG_RULES = {
    "controlled_vehicles": (INT, 1, 8), "lanes_count": (INT, 2, 6), "duration": (INT, 1, 10_000),
    "policy_frequency": (INT, 1, 100), "simulation_frequency": (INT, 1, 100), "platoon_lane": (INT, 0, 5),
    "vehicles_count": (INT, 1, 64), "platoon_start_x": (NUMBER, 0.0, 1e4), "platoon_speed": (NUMBER, 0.0, 40.0),
    "hdv_beside_share": (NUMBER, 0.0, 1.0), "hdv_min_gap": (NUMBER, 0.0, 1e3), "platoon_gap": (PAIR, 0.0, 1e3),
    "hdv_speed": (PAIR, 0.0, 40.0), "hdv_target_speed": (PAIR, 0.0, 40.0), "hdv_ahead": (PAIR, -1e4, 1e4),
    **dict.fromkeys(("fast_observation", "terminate_on_crash", "av_gap_keeping", "av_flags", "team_reward",
                     "safety_supervisor"), (BOOL, None, None)),
}


def check_config(config: dict) -> None:
    """ValueError, in one line naming the key and what it accepts, for a value of this env's own keys that is of
    the wrong type or out of range (CONFIG_RULES; target_speeds: increasing speeds in [0, 40] m/s)."""
    number = lambda v: isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v)  # noqa
    for key, (kind, low, high) in CONFIG_RULES.items():
        v = config[key]
        if kind == BOOL:
            ok = isinstance(v, (bool, np.bool_))
        elif kind == PAIR:
            ok = isinstance(v, (list, tuple)) and len(v) == 2 and all(map(number, v)) and low <= v[0] <= v[1] <= high
        else:
            ok = number(v) and (kind != INT or v == int(v)) and low <= v <= high
        if not ok:
            where = "" if kind == BOOL else f" in [{low:g}, {high:g}]"
            raise ValueError(f"env_config {key} must be {kind}{where}, got {v!r}")
    speeds = config["target_speeds"]
    if not (isinstance(speeds, (list, tuple)) and speeds and all(map(number, speeds))
            and all(0 <= a < b <= 40 for a, b in zip(speeds, speeds[1:])) and 0 <= speeds[0] <= 40):
        raise ValueError(f"env_config target_speeds must be increasing speeds in [0, 40] m/s, got {speeds!r}")
    if config["platoon_lane"] >= config["lanes_count"]:
        raise ValueError(f"env_config platoon_lane must be a lane of the road, 0-{config['lanes_count'] - 1}, got "
                         f"{config['platoon_lane']}")


def scene_config(preset: str | None = "default", **config) -> dict:
    """The env keys of the named scene ``preset`` ("default" or "paper", see ``SCENES``; None: none, make_env's own
    defaults) with ``config`` on top; a "reward" dict merges field by field into the scene's. A fresh dict."""
    if preset is None:
        base = {}
    elif isinstance(preset, str) and preset in SCENES:
        base = SCENES[preset]
    else:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(map(repr, SCENES))}, "
                         "or None for make_env's own defaults (the paper's scene)")
    scene = copy.deepcopy(base)
    for key, value in config.items():
        if key == "reward" and isinstance(value, dict) and isinstance(scene.get("reward"), dict):
            scene["reward"] = {**scene["reward"], **value}
        else:
            scene[key] = value
    return scene


def unshielded(env_config: dict) -> dict | None:
    """A scene's env_config with both safety layers off, or None where neither is on (nothing to take off)."""
    if not any(env_config.get(k) for k in SAFETY_LAYERS_OFF):
        return None
    return {**env_config, **SAFETY_LAYERS_OFF}
