"""Benchmark of step 3: the environment's speed with the numpy and with highway-env's observation, then on plain
floats (`AlongXLane`'s projection, `PlatoonRoad`'s neighbour search) and with highway-env's, and where a step's time
goes (cProfile). `python -m platoon bench env` prints them; notebook 03 imports this module.
"""
from __future__ import annotations

import cProfile
import pstats
import time

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from platoon.env import ACTIONS, PlatoonOvertakingEnv, make_env
from platoon.observation import FastKinematicObservation
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.vehicles import AlongXLane, PlatoonRoad


def bench_steps(fast_observation: bool, density: str = "high", steps: int = 300, seed: int = 0,
                env_config: dict | None = None) -> tuple[int, float]:
    """(env steps, seconds) of ``steps`` steps with seeded random actions; a crash starts the next seeded episode.
    `env_config`: on top of the paper's scene (None: the paper's)."""
    env = make_env(density, **{**(env_config or {}), "fast_observation": fast_observation})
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


def bench_plain_floats(ours: bool, density: str = "high", steps: int = 300, seed: int = 0) -> tuple[int, float]:
    """`bench_steps` (numpy observation) in the default scene, whose gap keeping asks for each AV's leader at every
    simulation step, on plain floats (`AlongXLane.local_coordinates`, `PlatoonRoad.neighbour_vehicles`), or with
    highway-env's (`StraightLane.local_coordinates`, `Road.neighbour_vehicles`) put back for the measurement."""
    if ours:
        return bench_steps(True, density, steps, seed, DEFAULT_ENV_CONFIG)
    mine = AlongXLane.local_coordinates, PlatoonRoad.neighbour_vehicles
    AlongXLane.local_coordinates = StraightLane.local_coordinates
    PlatoonRoad.neighbour_vehicles = Road.neighbour_vehicles
    try:
        return bench_steps(True, density, steps, seed, DEFAULT_ENV_CONFIG)
    finally:
        AlongXLane.local_coordinates, PlatoonRoad.neighbour_vehicles = mine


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
