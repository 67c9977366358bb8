"""Step 3, the platoon by hand: the scripted platoon (the feasibility proof, a reference and DQfD's teacher) and
hand-built scenes (vehicles placed where a test or a diagnosis needs them).
"""
from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from platoon.env import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, PlatoonOvertakingEnv


def scripted_actions(env: PlatoonOvertakingEnv) -> np.ndarray:
    """A hand-written platoon (the feasibility proof and a reference row of the comparison): 4 actions.

    The leader changes lane when a slower vehicle is close ahead and the other lane is free; each follower takes
    its predecessor's lane when that is free; speed follows the gap ahead (a follower also matches its
    predecessor's set speed, keeping the gap inside the 36-60 m safety distance). ``env`` is the unwrapped env.
    """
    avs = env.controlled_vehicles
    x = np.array([v.position[0] for v in env.road.vehicles])
    lane = np.array([v.lane_index[2] for v in env.road.vehicles])
    target_lane = np.array([getattr(v, "target_lane_index", v.lane_index)[2] for v in env.road.vehicles])
    speed = np.array([v.speed for v in env.road.vehicles])
    top = env.config["target_speeds"][-1]

    def ahead(i: int, in_lane: int) -> tuple[float, float]:
        """Gap [m] and speed of the nearest vehicle ahead of vehicle i in a lane (inf, inf if none)."""
        dx = np.where(((lane == in_lane) | (target_lane == in_lane)) & (x > x[i]), x - x[i], np.inf)
        j = int(np.argmin(dx))
        return (float(dx[j]), float(speed[j])) if np.isfinite(dx[j]) else (np.inf, np.inf)

    def free(i: int, in_lane: int) -> bool:
        """No vehicle in the lane within 15 m ahead and 10 m behind, widened by the closing speed over 3 s."""
        others = np.flatnonzero(((lane == in_lane) | (target_lane == in_lane)) & (np.arange(len(x)) != i))
        dx, dv = x[others] - x[i], speed[others] - speed[i]
        front, rear = (dx >= 0), (dx < 0)
        return not ((front & (dx < 15 + 3 * np.maximum(-dv, 0))).any()
                    or (rear & (-dx < 10 + 3 * np.maximum(dv, 0))).any())

    actions = []
    for k, av in enumerate(avs):
        i = env.road.vehicles.index(av)
        own, other = lane[i], 1 - lane[i]
        gap, v_front = ahead(i, own)
        change = None
        if lane[i] == target_lane[i]:  # not already changing lane
            if k == 0 and gap < 80 and v_front < top - 1 and free(i, other):
                change = other
            elif k > 0 and target_lane[env.road.vehicles.index(avs[k - 1])] != own and free(i, other):
                change = other
        if change is not None:
            actions.append(LANE_LEFT if change < own else LANE_RIGHT)
            continue
        safe = env.config["reward"].t_h * speed[i] + 12.0  # [m] keep at least 1.2 s + a margin to the vehicle ahead
        if gap < safe:
            actions.append(SLOWER)
        elif k == 0:
            actions.append(FASTER if gap > safe + 20 or v_front >= speed[i] else IDLE)
        else:
            pred = avs[k - 1]
            d_pred = pred.position[0] - av.position[0]
            if d_pred > 55 and gap > safe + 10:
                actions.append(FASTER)
            elif d_pred < 40 or av.target_speed > pred.target_speed:
                actions.append(SLOWER if av.target_speed >= pred.target_speed else IDLE)
            elif av.target_speed < pred.target_speed:
                actions.append(FASTER)
            else:
                actions.append(IDLE)
    return np.array(actions, dtype=np.int64)


def scripted_policy(env, obs) -> np.ndarray:
    """The scripted platoon as a policy ``policy(env, obs) -> actions`` (it reads the env, not the observation)."""
    return scripted_actions(env)


# ----- hand-built scenes (tests, step 6's diagnostics) -----------------------------------------------------------
def place(env: PlatoonOvertakingEnv, vehicle: Vehicle, x: float, lane: int, speed: float, heading: float = 0.0) -> None:
    """Put a vehicle on lane `lane` at longitudinal x, driving straight at `speed` (kept as its target); an HDV
    placed this way no longer changes lane."""
    index = ("0", "1", lane)
    vehicle.lane_index = vehicle.target_lane_index = index
    vehicle.lane = env.road.network.get_lane(index)
    vehicle.position = vehicle.lane.position(x, 0.0)
    vehicle.heading, vehicle.speed, vehicle.target_speed = heading, speed, speed
    if isinstance(vehicle, IDMVehicle):
        vehicle.enable_lane_change = False


def arrange(env: PlatoonOvertakingEnv, avs, hdvs) -> PlatoonOvertakingEnv:
    """Place the AVs (leader first) and HDVs of an env that has been reset, each at (x, lane, speed); HDVs left over
    park 5 km ahead in lane 0, and missing ones are added. The pass counts still count from the reset: call
    ``env.mark_start()`` to count from here."""
    for av, spec in zip(env.controlled_vehicles, avs, strict=True):
        place(env, av, *spec)
    while len(env.hdvs) < len(hdvs):
        extra = IDMVehicle(env.road, [0.0, 0.0], speed=20.0)
        env.hdvs.append(extra)
        env.road.vehicles.append(extra)
    for k, h in enumerate(env.hdvs):
        place(env, h, *(hdvs[k] if k < len(hdvs) else (5000.0 + 100 * k, 0, 20.0)))
    return env


def hand_scene(env: PlatoonOvertakingEnv, avs, hdvs, seed: int = 0) -> PlatoonOvertakingEnv:
    """Reset with `seed`, then `arrange` the vehicles."""
    env.reset(seed=seed)
    return arrange(env, avs, hdvs)
