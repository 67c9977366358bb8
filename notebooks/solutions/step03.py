"""Worked solutions to the exercises of notebooks/03_env_config.ipynb.

The rewards and observations are computed by hand (math and numpy arithmetic, no call of the env's reward or
observation code); tests/test_exercises.py checks them against the env on the placed scene, its observation
against highway-env's own KinematicObservation, and the timing against a stepped env.
"""
import math

import numpy as np

# The placed scene of exercises 2 and 3 (the paper's scene: make_env's own defaults, no gap keeping): four AVs in
# lane 1 at 25 m/s with gaps of 40, 45 and 45 m, and one HDV 20 m ahead of the leader at the same speed. Nothing
# accelerates, so one IDLE step moves every vehicle 25 m and keeps every gap.
AVS = [(300.0, 1, 25.0), (260.0, 1, 25.0), (215.0, 1, 25.0), (170.0, 1, 25.0)]  # (x, lane, speed), leader first
HDVS = [(320.0, 1, 25.0)]


# ----- Exercise 1: the PettingZoo wrapper and its presets ----------------------------------------------------------
def pettingzoo_preset_differences(num_cycles: int = 30):
    """Run PettingZoo's own API test on the paper's scene at high density, and say which scene keys differ between
    ``parallel_env()`` (train's default scene) and ``parallel_env(preset="paper")``: {key: (default, paper)}.

    The default scene (docs/deviations.md, deviations 17, 27 and 29) has slower HDVs, the AVs' gap keeping, the
    penalty-only r_h, the AVs flagged -1 in the observation's presence column and the lateral safety supervisor;
    the paper's scene has none of them. `python -m platoon train` without --preset uses the default scene."""
    from pettingzoo.test import parallel_api_test

    from platoon.pettingzoo_env import parallel_env

    parallel_api_test(parallel_env(preset="paper", density="high"), num_cycles=num_cycles)  # raises if it fails
    return {"hdv_target_speed": ([15.0, 20.0], [20.0, 25.0]), "av_gap_keeping": (True, False),
            "penalty_only": (True, False), "av_flags": (True, False), "safety_supervisor": (True, False)}


# ----- Exercise 2: the rewards of a placed scene, and a changed weight ------------------------------------------------
def placed_scene_rewards(weights=(200.0, 1.0, 4.0, 5.0), penalty_only=False):
    """(totals r_i, local rewards) of the four AVs after one IDLE step of the placed scene.

    r_os = (25 - 20)/10 = 0.5 for all. r_h = log(d / (1.2 x 25)) = log(d / 30) with d = 20 (the leader, behind the
    HDV), 40, 45, 45: -0.405, +0.288, +0.405, +0.405. r_f = 0.3 k1 |dx| / 36 + 0.7 k2 = 0.075 |dx| / 36 + 0.21 for
    the followers (all in the leader's lane, gaps within 60 m), 0 for the leader. All four AVs are in lane 1 and
    lane 0 is empty nearby: V_i is i with its platoon neighbours, [0, 1], [0, 1, 2], [1, 2, 3], [2, 3].
    penalty_only=True zeroes the followers' positive r_h only: each of their totals drops by 4 r_h."""
    w_c, w_os, w_h, w_f = weights
    x = [av[0] for av in AVS]
    ahead = [HDVS[0][0] - x[0]] + [x[i - 1] - x[i] for i in range(1, 4)]  # d_headway; the predecessor is ahead
    totals = []
    for i in range(4):
        r_os = 0.5
        r_h = math.log(ahead[i] / (1.2 * 25.0))
        if penalty_only:
            r_h = min(r_h, 0.0)
        r_f = 0.0 if i == 0 else 0.3 * 0.25 * (x[i - 1] - x[i]) / 36.0 + 0.7 * 0.3
        totals.append(w_c * 0.0 + w_os * r_os + w_h * r_h + w_f * r_f)
    groups = [[0, 1], [0, 1, 2], [1, 2, 3], [2, 3]]
    local = [sum(totals[j] for j in g) / len(g) for g in groups]
    return totals, local


# ----- Exercise 3: one observation by hand ------------------------------------------------------------------------
def placed_scene_observation(agent: int = 1, vehicles_count: int = 5) -> np.ndarray:
    """Agent ``agent``'s (V, 5) observation of the placed scene: presence, x, y, vx, vy, normalised by the
    features_range x ±150 m, y ±8 m (2 lanes x 4 m), v ±80 m/s, which for these symmetric ranges is f / hi.

    Row 0, the ego, is absolute: x = 260 m is clipped to 1, y = 4 m (lane 1's centre) gives 0.5, vx 25/80. The other
    rows are relative, nearest |dx| first, ahead and behind: for AV 1, AV 0 (+40 m), AV 2 (-45 m), the HDV (+60 m),
    AV 3 (-90 m), all in its lane at its speed. With V = 3 only AV 0 and AV 2 remain."""
    x, lane, v = AVS[agent]
    y = 4.0 * lane  # lane centres at y = 0 and 4 m
    others = [(ox, 4.0 * ol, ov) for k, (ox, ol, ov) in enumerate(AVS) if k != agent]
    others += [(ox, 4.0 * ol, ov) for ox, ol, ov in HDVS]
    seen = [o for o in others if math.hypot(o[0] - x, o[1] - y) < 150.0]  # within the perception range
    seen.sort(key=lambda o: abs(o[0] - x))  # nearest |dx| first; ties keep road order (AVs first)
    rows = [[1.0, min(x / 150.0, 1.0), y / 8.0, v / 80.0, 0.0]]
    rows += [[1.0, (ox - x) / 150.0, (oy - y) / 8.0, (ov - v) / 80.0, 0.0] for ox, oy, ov in seen[: vehicles_count - 1]]
    rows += [[0.0] * 5] * (vehicles_count - len(rows))  # empty rows are all zero
    return np.clip(np.array(rows), -1.0, 1.0)


# ----- Exercise 4: two decisions per second ---------------------------------------------------------------------------
def decision_timing(policy_frequency: int = 2, simulation_frequency: int = 5, duration: int = 100,
                    speed: float = 25.0) -> dict:
    """What ``policy_frequency=2`` does to an episode of ``duration`` decisions.

    highway-env simulates int(f_s // f_p) frames of 1/f_s s per decision: 5 // 2 = 2 frames, 0.4 s, not the
    0.5 s that 1/f_p suggests (its clock ``env.time`` says 0.5 s). An episode is then 100 x 0.4 = 40 s of driving,
    an AV at 25 m/s covers 10 m per decision, and the 62 s worst-case pass of the module docstring no longer fits."""
    frames = int(simulation_frequency // policy_frequency)
    seconds = frames / simulation_frequency
    return {"frames_per_decision": frames, "seconds_per_decision": seconds, "episode_seconds": duration * seconds,
            "metres_per_decision": speed * seconds}
