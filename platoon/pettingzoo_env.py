"""The platoon-overtaking scene as a PettingZoo ``ParallelEnv`` (step 3's ecosystem bridge).

Agents ``av_0`` (the platoon leader) .. ``av_3``; each observes its own V x 5 matrix, acts with one of the 5
meta-actions and receives its local reward of Eq. 1. When any AV crashes the episode ends for all agents
(``terminations``); after 100 steps it is truncated for all. Passes ``pettingzoo.test.parallel_api_test``, so
other MARL libraries can train on the scene.

The scene is the one training uses: ``parallel_env()`` is the project's default scene (``DEFAULT_ENV_CONFIG``, as
``TrainConfig``'s default and ``train`` without ``--preset``), ``parallel_env(preset="paper")`` the paper's
(``PAPER_ENV_CONFIG``, as ``train --preset paper``), and ``preset=None`` make_env's own defaults, for a config that
already names every key it changes (as a run's ``TrainConfig.env_config`` does). Further keys go on top
(``platoon.env.scene_config``): ``parallel_env(density="high", duration=50, reward={"k1": 0.5})``.
"""
from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from platoon.env import ACTIONS, PlatoonOvertakingEnv, make_env
from platoon.scenes import scene_config


class PlatoonParallelEnv(ParallelEnv):
    metadata = {"name": "platoon_overtaking_v0", "render_modes": ["rgb_array"]}

    def __init__(self, render_mode: str | None = None, preset: str | None = "default", **config):
        """preset: "default" (the project's scene), "paper", or None (make_env's own); config: env keys on top."""
        self.env: PlatoonOvertakingEnv = make_env(render_mode=render_mode, **scene_config(preset, **config))
        self.render_mode = render_mode
        self.possible_agents = [f"av_{i}" for i in range(self.env.config["controlled_vehicles"])]
        self.agents = []

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        box = self.env.observation_space
        return spaces.Box(low=box.low[0], high=box.high[0], dtype=box.dtype)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(len(ACTIONS))

    def _split(self, obs: np.ndarray) -> dict:
        return {agent: obs[i] for i, agent in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return self._split(obs), {agent: dict(info) for agent in self.agents}

    def step(self, actions: dict):
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"actions needed for every live agent {self.agents}; missing {sorted(missing)}")
        obs, _, terminated, truncated, info = self.env.step([actions[a] for a in self.possible_agents])
        rewards = {a: info["agents_rewards"][i] for i, a in enumerate(self.possible_agents)}
        terminations = {a: bool(terminated) for a in self.possible_agents}
        truncations = {a: bool(truncated) for a in self.possible_agents}
        infos = {a: {"crashed": info["agents_terminated"][i]} for i, a in enumerate(self.possible_agents)}
        if terminated or truncated:
            self.agents = []
        return self._split(obs), rewards, terminations, truncations, infos

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


def parallel_env(preset: str | None = "default", **config) -> PlatoonParallelEnv:
    """``parallel_env(density="middle", render_mode="rgb_array")``: the scene ``preset`` ("default", as ``train``;
    "paper"; None: make_env's own defaults) with env keys (those of the env's default_config) on top."""
    return PlatoonParallelEnv(preset=preset, **config)
