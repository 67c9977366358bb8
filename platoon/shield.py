"""Step 5c: the shield teaches (safe RL's shielding; beyond the paper, docs/deviations.md, deviation 32).

The default scene drives the AVs inside two safety layers (step 3, `platoon.vehicles`): the supervisor turns an
unsafe lane change into IDLE (a veto), and gap keeping lowers an AV's acceleration when the vehicle ahead is too
close. Alg. 1 line 9 stores the action the env executed and the env's reward, so nothing in the loss says that a
layer saved the agent: with the layers off the same network crashes. Three `TrainConfig` options make the layers
teach (each a part of the deviation); step 6's safety screen chose the first two as the default ("teach": a
penalty of 10 per veto and 1 per gap-keeping AV-step, the proposed action stored) and no curriculum. They act only
where a layer is on: in a scene without the layers (the paper's) nothing is vetoed or braked, so nothing changes.

1. A penalty in the AV's own stored reward whenever a layer overrides it ([alshiekh2018] punish the proposal the
   shield replaced; [krasowski2022] found a penalty each time the safety verification engages helps training):

       r'_i = r_i - w_veto [AV i's lane change was vetoed] - w_gap [gap keeping lowered AV i's acceleration],

   r_i the local reward of Eq. 1 (`info["agents_rewards"]`), w_veto = `veto_penalty`, w_gap =
   `gap_keeping_penalty`, in the env's reward units (the learner scales r' by `reward_scale` as it scales r).
   It is the learner's alone: the env's reward, and every return the repo reports, stay as they were.
2. The transition stored with the action the agent proposed (`store_proposed`), not the one executed: after a
   veto the row is (s, LANE_LEFT, r', s') where s' followed from IDLE, so the Q-value of the unsafe proposal is
   trained toward IDLE's outcome minus the penalty and falls below IDLE's. (Gap keeping leaves the meta-action
   as it was; only a veto makes the two actions differ.)
3. A shield curriculum (`unshielded_episodes`): the last that many training episodes are played with both layers
   off (`scenes.unshielded`), so the learner meets its own mistakes before it is evaluated.

DQfD's demonstrations (step 5b) stay the teacher's executed actions and the env's rewards. The periodic
evaluation plays the run's own scene, layers included.
"""
from __future__ import annotations

import numpy as np

from platoon.env import PlatoonOvertakingEnv, make_env
from platoon.scenes import unshielded


def stored(action: np.ndarray, info: dict, config) -> tuple[np.ndarray, np.ndarray]:
    """The agents' transitions' (action (n_agents,) int64, reward (n_agents,) float32) for one env step: the
    proposed `action` or the executed one (`store_proposed`), and r'_i of the module docstring."""
    vetoed = np.asarray(info["agents_vetoed"], dtype=np.float32)    # (n_agents,) 1 where the supervisor vetoed
    braked = np.asarray(info["agents_gap_kept"], dtype=np.float32)  # (n_agents,) 1 where gap keeping braked
    # r'_i = r_i - w_veto [vetoed_i] - w_gap [gap kept_i]
    reward = (np.asarray(info["agents_rewards"], dtype=np.float32) - np.float32(config.veto_penalty) * vetoed
              - np.float32(config.gap_keeping_penalty) * braked)
    taken = np.asarray(action if config.store_proposed else info["action"], dtype=np.int64)
    return taken, reward


def layers_on(config, episode: int) -> bool:
    """Whether training episode `episode` (0, 1, ...) has the scene's safety layers: all but the last
    `unshielded_episodes` do."""
    return episode < config.episodes - config.unshielded_episodes


def curriculum_envs(config, env: PlatoonOvertakingEnv) -> dict[bool, PlatoonOvertakingEnv]:
    """{layers on: `env` (the run's scene), layers off: the same scene unshielded} (`env` for both without a
    curriculum, or where the scene has no layer to take off)."""
    off = unshielded(config.env_config) if config.unshielded_episodes else None
    return {True: env, False: env if off is None else make_env(config.density, **off)}
