"""Step 5, its yardstick: greedy evaluation, the reference platoons, and which env seeds are which (paper §4).

A policy is any ``policy(env, obs) -> actions`` with obs (n_agents, V, 5) and actions (n_agents,) int. `play`
drives it greedily, one episode per env seed (`env.rollout`), and records each episode's metrics; `evaluate`
averages them.
A learner is read against trivial platoons of its own scene: every constant platoon (every AV one meta-action,
every step), uniform random actions, the scripted platoon (`platoon.scripted.scripted_actions`) and an open-loop
two-phase plan. The paper reports only training rewards; these references are ours.

Env seeds, one definition for every step:
    10^6 + 10^4 s + e          training episode e of training seed s (`training_seeds`)
    10^6 + 10^4 s + 5000 + k   demonstration episode k of seed s (DQfD, step 5b; `demo_seeds`)
    100-104                    the periodic evaluation during training (Fig. 4; `PERIODIC_EVAL_SEEDS`)
    200-219                    held-out scenes of the screens and the records (`HELD_OUT_SEEDS`, a sweep's default)
    300-349                    held-out scenes of the first confirmations (`compare.CONFIRMATION_SCENES`), seen by no
                               choice
    400-449                    held-out scenes of the default's confirmation after the safety screen
                               (`compare.SAFETY_CONFIRMATION_SCENES`), seen by no choice
Training never sees an evaluation seed; a run is evaluated once trained on its own held-out scenes (`sweep.Run`).
"""
from __future__ import annotations

import numpy as np
import torch

from platoon.env import ACTIONS, make_env, rollout
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.scripted import scripted_policy

TRAIN_SEED_BASE = 1_000_000
DEMO_SEED_OFFSET = 5_000
PERIODIC_EVAL_SEEDS = (100, 101, 102, 103, 104)
HELD_OUT_SEEDS = tuple(range(200, 220))


def training_seeds(seed: int, episodes: int) -> range:
    """Env seeds of training seed `seed`'s episodes 0 .. episodes-1."""
    start = TRAIN_SEED_BASE + 10_000 * seed
    return range(start, start + episodes)


def demo_seeds(seed: int, demo_episodes: int) -> range:
    """Env seeds of training seed `seed`'s demonstration episodes 0 .. demo_episodes-1 (after its training ones)."""
    start = TRAIN_SEED_BASE + 10_000 * seed + DEMO_SEED_OFFSET
    return range(start, start + demo_episodes)


# ----- policies -----------------------------------------------------------------------------------------------
def greedy_policy(q_net: torch.nn.Module):
    """The learned platoon without exploration: the mean network (NoisyNet, eval mode) or ε = 0 (MADQN)."""

    @torch.no_grad()
    def policy(env, obs):
        q_net.eval()
        actions = q_net(torch.as_tensor(obs)).argmax(dim=1).numpy()  # (n_agents, 5) -> (n_agents,)
        q_net.train()
        return actions

    return policy


def random_policy(seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda env, obs: rng.integers(0, len(ACTIONS), len(obs))


def constant_policy(action: int | str):
    """A trivial platoon: every AV takes the same meta-action (an index or a name of ACTIONS) at every step."""
    index = ACTIONS.index(action) if isinstance(action, str) and action in ACTIONS else action
    if not (isinstance(index, (int, np.integer)) and 0 <= index < len(ACTIONS)):
        raise ValueError(f"unknown action {action!r}; valid: {', '.join(ACTIONS)} or 0-{len(ACTIONS) - 1}")
    return lambda env, obs: np.full(len(obs), int(index), dtype=np.int64)


def two_phase_policy(env, obs):
    """An open-loop plan of two phases: every AV LANE_LEFT at the first step, FASTER at every later one."""
    return np.full(len(obs), ACTIONS.index("LANE_LEFT" if env.unwrapped.steps == 0 else "FASTER"), dtype=np.int64)


# A learner that does not beat the best constant platoon of its scene has not learned to drive.
REFERENCE_POLICIES = ("scripted", "random", *(f"constant:{a}" for a in ACTIONS), "two-phase")


def reference_policy(name: str):
    """"scripted", "random" (seed 0), "constant:<ACTION>" or "two-phase" -> the policy; anything else raises,
    naming the valid."""
    if name == "scripted":
        return scripted_policy
    if name == "random":
        return random_policy(0)
    if name == "two-phase":
        return two_phase_policy
    if name.startswith("constant:") and name.split(":", 1)[1] in ACTIONS:
        return constant_policy(name.split(":", 1)[1])
    raise ValueError(f"unknown reference policy {name!r}; valid: {', '.join(REFERENCE_POLICIES)}")


# ----- episodes and their metrics -----------------------------------------------------------------------------
def play(policy, density: str, seeds, env_config: dict | None = None) -> list[dict]:
    """One greedy episode of ``policy(env, obs) -> actions`` per env seed -> one dict of its metrics per episode.
    env_config None: the default scene (DEFAULT_ENV_CONFIG); {}: make_env's own, the paper's."""
    env = make_env(density, **(DEFAULT_ENV_CONFIG if env_config is None else env_config))
    rows = []
    for seed in seeds:
        episode = list(rollout(env, policy, seed))
        ret, steps, info, obs = sum(s.reward for s in episode), len(episode), episode[-1].info, episode[-1].next_obs
        rows.append({"seed": int(seed), "return": ret, "crashed": info["crashed"], "steps": steps,
                     "hdvs_to_pass": info["hdvs_to_pass"], "overtakes": info["overtakes"],
                     "own_lane_to_pass": info["own_lane_to_pass"], "own_lane_overtakes": info["own_lane_overtakes"],
                     "cohesion": info["cohesion"], "mean_speed": info["mean_speed"],
                     "vetoes": info["vetoes"], "gap_keeping": info["gap_keeping"],
                     # the share of AV-steps with a time headway below t_h
                     "headway_violations": info["headway_violations"] / (steps * len(obs))})
    return rows


# The table headings of the pass counts, named for what they count (`summarise_episodes`)
LABELS = {"overtake_rate": "passed-all rate (any lane)", "mean_overtakes": "HDVs passed (any lane)",
          "own_lane_overtake_rate": "own-lane overtake rate", "mean_own_lane_overtakes": "own-lane overtakes"}
EVAL_METRICS = ("mean_return", "collision_rate", "overtake_rate", "mean_overtakes", "own_lane_overtake_rate",
                "mean_own_lane_overtakes", "cohesion", "mean_speed", "headway_violations", "mean_vetoes",
                "mean_gap_keeping")  # the means `evaluate` reports
EPISODE_FIELDS = ("seeds", "returns", "collisions", "vetoes", "gap_keeping")  # one value per episode, in seed order


def summarise_episodes(rows: list[dict]) -> dict:
    """Per-episode metrics (``play``) -> their means over the episodes (EVAL_METRICS), and beside them one value
    per episode (EPISODE_FIELDS), so that two policies can be paired scene by scene. Two rates:
    ``overtake_rate``, the share of episodes in which every HDV that started ahead of the rear AV ends behind
    every AV (in either lane; an episode with nothing to pass counts as done), and ``own_lane_overtake_rate``, the
    same over the HDVs that started in the platoon's lane, among the episodes that have one (nan if none has).
    The safety layers: ``vetoes``, the lane changes the supervisor replaced by IDLE, and ``gap_keeping``, the
    AV-steps on which gap keeping lowered an AV's acceleration, per episode (0 where the layer is off)."""
    mean = lambda key: float(np.mean([float(r[key]) for r in rows]))  # noqa: E731
    own = [r["own_lane_overtakes"] == r["own_lane_to_pass"] for r in rows if r["own_lane_to_pass"] > 0]
    return {"mean_return": mean("return"), "collision_rate": mean("crashed"),
            "overtake_rate": float(np.mean([r["overtakes"] == r["hdvs_to_pass"] for r in rows])),
            "mean_overtakes": mean("overtakes"),
            "own_lane_overtake_rate": float(np.mean(own)) if own else float("nan"),
            "mean_own_lane_overtakes": mean("own_lane_overtakes"),
            "cohesion": mean("cohesion"), "mean_speed": mean("mean_speed"),
            "headway_violations": mean("headway_violations"), "mean_vetoes": mean("vetoes"),
            "mean_gap_keeping": mean("gap_keeping"), "episodes": len(rows),
            "seeds": [int(r["seed"]) for r in rows], "returns": [float(r["return"]) for r in rows],
            "collisions": [int(r["crashed"]) for r in rows], "vetoes": [int(r["vetoes"]) for r in rows],
            "gap_keeping": [int(r["gap_keeping"]) for r in rows]}


def evaluate(policy, density: str, seeds, env_config: dict | None = None) -> dict:
    """Greedy episodes of ``policy(env, obs) -> actions`` on the given env seeds -> the summary metrics
    (``summarise_episodes`` of ``play``)."""
    return summarise_episodes(play(policy, density, seeds, env_config))


@torch.no_grad()
def q_diagnostics(q_net: torch.nn.Module, obs: np.ndarray, generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What a network's Q-values say about observations obs (N, V, 5) ->
        gap (N,):    max_a Q(s, a) - the second-highest Q(s, a) of the mean network (the action gap),
        spread (N,): mean over a of |Q(s, a, ξ_i) - Q(s, a)|, one fresh noise sample ξ_i per row drawn from
                     `generator` (0 for plain layers): how far the noise moves the Q-values it acts on."""
    x = torch.as_tensor(obs)
    q_net.eval()
    mean = q_net(x)                                   # (N, 5): W = μ
    q_net.train()
    top2 = mean.topk(2, dim=1).values                 # (N, 2)
    if getattr(q_net, "noisy", False):
        spread = (q_net(x, noise_per_row=generator) - mean).abs().mean(dim=1)
    else:
        spread = torch.zeros(len(x))
    return (top2[:, 0] - top2[:, 1]).numpy(), spread.numpy()
