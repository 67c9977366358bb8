"""Step 3, what an agent sees (paper §2.1.2): the V x 5 kinematic observation of every AV at once.

Per agent a V x 5 matrix (presence, x, y, vx, vy) of the ego and its V-1 nearest vehicles
within 150 m, ahead and behind, relative to the ego, normalised and clipped to [-1, 1] exactly as highway-env's
``KinematicObservation`` does with ``see_behind=True`` and the ``features_range`` below. The ego row keeps
highway-env's convention (absolute values, then normalised). All agents: an array of shape (4, V, 5).
``fast_observation=True`` (default) computes it in numpy (``FastKinematicObservation``); ``False`` uses
highway-env's own pandas-based class with the same settings.
The tests use highway-env as the oracle.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import MultiAgentObservation, ObservationType


def observation_space(n_agents: int, vehicles_count: int) -> spaces.Box:
    """(n_agents, V, 5) in [-1, 1]: presence, x, y, vx, vy after highway-env's normalisation and clipping."""
    return spaces.Box(low=-1.0, high=1.0, shape=(n_agents, vehicles_count, 5), dtype=np.float32)


class FastKinematicObservation(ObservationType):
    """highway-env's ``KinematicObservation`` (sorted, see_behind, relative, normalised, clipped) in numpy.

    For every agent at once: (n_agents, V, 5) float32. Same arithmetic in the same order as highway-env, so the
    result is equal, not just close; the Gymnasium space is the one highway-env's ``MultiAgentObservation`` of
    ``KinematicObservation`` would give, stacked.
    """

    def __init__(self, env: AbstractEnv, vehicles_count: int, features_range: dict, perception: float,
                 av_flags: bool = False):
        super().__init__(env)
        self.vehicles_count = vehicles_count
        self.perception = perception
        self.av_flags = av_flags  # presence -1 for an observed AV, 1 for an HDV (a deviation, 27)
        # (4,) lows and spans of x, y, vx, vy, as utils.lmap(v, [lo, hi], [-1, 1]) uses them
        self.lo = np.array([features_range[k][0] for k in ("x", "y", "vx", "vy")])
        self.hi = np.array([features_range[k][1] for k in ("x", "y", "vx", "vy")])

    def space(self) -> spaces.Space:
        return observation_space(len(self.env.controlled_vehicles), self.vehicles_count)

    def observe(self) -> np.ndarray:
        vehicles = self.env.road.vehicles
        agents = self.env.controlled_vehicles
        state = np.array([[1.0, *v.position, *v.velocity] for v in vehicles])  # (n, 5): presence, x, y, vx, vy
        index = np.array([vehicles.index(a) for a in agents])  # (A,) row of each agent in `state`
        ego = state[index]  # (A, 5)
        # relative (x, y, vx, vy) of every vehicle seen from every agent: (A, n, 4)
        rel = state[None, :, 1:] - ego[:, None, 1:]
        dist = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)  # (A, n) Euclidean, as np.linalg.norm
        visible = dist < self.perception
        visible[np.arange(len(agents)), index] = False  # not the ego itself
        obs = np.zeros((len(agents), self.vehicles_count, 5))
        obs[:, 0] = ego  # the ego row is absolute
        for a in range(len(agents)):
            seen = np.flatnonzero(visible[a])
            # nearest first by |longitudinal distance|, ties in road order (Python's sorted is stable)
            seen = seen[np.argsort(np.abs(rel[a, seen, 0]), kind="stable")][: self.vehicles_count - 1]
            is_av = np.isin(seen, index)  # (seen,) which observed vehicles are AVs
            obs[a, 1 : 1 + len(seen), 0] = np.where(is_av, -1.0, 1.0) if self.av_flags else 1.0
            obs[a, 1 : 1 + len(seen), 1:] = rel[a, seen]
        present = obs[..., 0:1] != 0  # (A, V, 1): padding rows stay exactly zero, as in highway-env
        # x -> -1 + (x - lo) * 2 / (hi - lo), clipped to [-1, 1] (utils.lmap, then np.clip)
        scaled = np.clip(-1.0 + (obs[..., 1:] - self.lo) * 2.0 / (self.hi - self.lo), -1, 1)
        obs[..., 1:] = np.where(present, scaled, 0.0)
        return obs.astype(np.float32)


class HighwayKinematicObservation(ObservationType):
    """highway-env's own ``MultiAgentObservation`` of ``KinematicObservation``, stacked to (n_agents, V, 5)."""

    def __init__(self, env: AbstractEnv, kinematics_config: dict):
        super().__init__(env)
        self.inner = MultiAgentObservation(env, observation_config=kinematics_config)
        self.vehicles_count = kinematics_config["vehicles_count"]

    def space(self) -> spaces.Space:
        return observation_space(len(self.env.controlled_vehicles), self.vehicles_count)

    def observe(self) -> np.ndarray:
        return np.stack(self.inner.observe()).astype(np.float32)
