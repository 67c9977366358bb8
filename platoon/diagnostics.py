"""Step 6, diagnostics: what a trained Q-network knows, read off its Q-values.

A learner that scores what a constant platoon scores (step 6's learned test) has either learned how good a state
is but not which action is better in it, or has not learned the values at all. The Q-values tell which:

    scenes()            three canonical scenes built by hand: a leader behind a slow HDV with the other lane free,
                        a follower behind its predecessor (nothing else near), and a follower whose predecessor has
                        just changed lane; each with the scripted platoon's actions as the reference
    q_in_scenes()       Q(s, ·) of each network for every agent of every scene, and its action gap
    q_along_episode()   Q(s_t, ·) of every agent along one greedy episode
    agreement()         how often the agents' greedy actions differ from each other, and from another network's
                        (the untrained one) on the same states, and which actions the greedy policy takes

The action gap is max_a Q(s, a) minus the second-highest Q(s, a) of the mean network (`evaluation.q_diagnostics`,
which `train` also logs per episode, with the noise's spread on the Q-values). Q-values are in the learner's
units: the env's reward times `reward_scale`.
"""
from __future__ import annotations

import numpy as np
import torch

from platoon.env import ACTIONS, make_env, rollout
from platoon.evaluation import greedy_policy
from platoon.madqn import QNetwork
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.scripted import hand_scene, scripted_actions

# name -> (AVs leader first, HDVs), each vehicle (x [m], lane, speed [m/s]), and the agent the scene is about.
# Lane 1 is the platoon's start lane (the right one), lane 0 the other; AVs 45 m apart, HDVs not placed park 5 km
# ahead.
SCENES = {
    "leader behind a slow HDV, other lane free": (
        [(250.0, 1, 20.0), (205.0, 1, 20.0), (160.0, 1, 20.0), (115.0, 1, 20.0)], [(300.0, 1, 15.0)], 0),
    "follower behind its predecessor, nothing else near": (
        [(250.0, 1, 20.0), (205.0, 1, 20.0), (160.0, 1, 20.0), (115.0, 1, 20.0)], [], 1),
    "follower whose predecessor has just changed lane": (
        [(250.0, 0, 20.0), (205.0, 1, 20.0), (160.0, 1, 20.0), (115.0, 1, 20.0)], [(300.0, 1, 15.0)], 1),
}


def scenes(density: str = "low", env_config: dict | None = None) -> dict[str, dict]:
    """Each canonical scene -> {"obs": (A, V, 5) observation, "agent": the AV it is about, "scripted": (A,) the
    scripted platoon's actions there}. env_config None: the default scene."""
    env = make_env(density, **(DEFAULT_ENV_CONFIG if env_config is None else env_config))
    out = {}
    for name, (avs, hdvs, agent) in SCENES.items():
        hand_scene(env, avs, hdvs)
        out[name] = {"obs": env.observation_type.observe(), "agent": agent, "scripted": scripted_actions(env)}
    return out


@torch.no_grad()
def q_values(q_net: QNetwork, obs: np.ndarray) -> np.ndarray:
    """Q(s, ·) of the mean network (NoisyNet: W = μ; what the greedy policy acts on). obs (A, V, 5) -> (A, 5)."""
    q_net.eval()
    q = q_net(torch.as_tensor(obs)).numpy()
    q_net.train()
    return q


def action_gap(q: np.ndarray) -> np.ndarray:
    """Best minus second-best Q-value along the last axis: (..., 5) -> (...)."""
    top = np.sort(q, axis=-1)
    return top[..., -1] - top[..., -2]


def q_in_scenes(networks: dict[str, QNetwork], density: str = "low", env_config: dict | None = None) -> list[dict]:
    """One row per (scene, network): the scene's agent's Q(s, ·) (5,), its greedy action, its action gap, and the
    scripted platoon's action for that agent."""
    rows = []
    for name, scene in scenes(density, env_config).items():
        k = scene["agent"]
        for label, net in networks.items():
            q = q_values(net, scene["obs"])[k]
            rows.append({"scene": name, "network": label, "agent": k, "q": q, "greedy": ACTIONS[int(q.argmax())],
                         "gap": float(action_gap(q)), "scripted": ACTIONS[int(scene["scripted"][k])]})
    return rows


def format_scenes(rows: list[dict]) -> str:
    """The rows of `q_in_scenes` as a markdown table, Q-values to 4 decimals (they differ in the third)."""
    lines = ["| scene | agent | network | " + " | ".join(f"Q({a})" for a in ACTIONS) + " | greedy | gap | scripted |",
             "|" + "---|" * (len(ACTIONS) + 6)]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['agent']} | {r['network']} | " + " | ".join(f"{v:.4f}" for v in r["q"])
                     + f" | {r['greedy']} | {r['gap']:.4f} | {r['scripted']} |")
    return "\n".join(lines)


def q_along_episode(q_net: QNetwork, density: str, seed: int, env_config: dict | None = None) -> dict:
    """One greedy episode -> {"q": (T, A, 5) Q(s_t, ·) of every agent, "actions": (T, A), "lanes": (T, A) each AV's
    lane after the step, "info": the last info}."""
    env = make_env(density, **(DEFAULT_ENV_CONFIG if env_config is None else env_config))
    episode = list(rollout(env, greedy_policy(q_net), seed))
    return {"q": np.array([q_values(q_net, s.obs) for s in episode]), "actions": np.array([s.action for s in episode]),
            "lanes": np.array([s.info["lanes"] for s in episode]), "info": episode[-1].info}


def agreement(q_net: QNetwork, other: QNetwork, density: str, seeds, env_config: dict | None = None) -> dict:
    """Greedy episodes of `q_net` on the env seeds -> how its greedy actions relate, on the states it visits:
        agents_differ:    share of steps on which not every agent takes the same action,
        differs_from:     share of agent-steps on which `other` (e.g. the untrained network) would act otherwise,
        action_share:     share of agent-steps of each action, {name: share},
        median_gap:       median action gap over the agent-steps."""
    env = make_env(density, **(DEFAULT_ENV_CONFIG if env_config is None else env_config))
    policy = greedy_policy(q_net)
    steps, differ, from_other, gaps, counts = 0, 0, 0, [], np.zeros(len(ACTIONS))
    for seed in seeds:
        for s in rollout(env, policy, seed):
            theirs = q_values(other, s.obs).argmax(axis=1)
            steps += 1
            differ += int((s.action != s.action[0]).any())
            from_other += int((s.action != theirs).sum())
            gaps.extend(action_gap(q_values(q_net, s.obs)))
            counts += np.bincount(s.action, minlength=len(ACTIONS))
    agent_steps = counts.sum()
    return {"steps": steps, "agents_differ": differ / steps, "differs_from": float(from_other / agent_steps),
            "action_share": {a: float(c / agent_steps) for a, c in zip(ACTIONS, counts)},
            "median_gap": float(np.median(gaps))}

