"""Step 3, the vehicles and the road: the AVs' two safety layers, and a road whose collision check skips far pairs
and whose lanes and neighbour search run on plain floats (all give highway-env's results, faster).

Both layers are named deviations (docs/deviations.md), each an env key that is off in the paper's scene and on in
the default one: ``av_gap_keeping`` (longitudinal: `GapKeepingMDPVehicle` brakes, as IDM's interaction term
would, when the vehicle ahead is too close) and ``safety_supervisor`` (lateral: `supervise` turns an unsafe lane
change into IDLE, after [chen2021]'s priority-based supervisor). The meta-actions stay the agents' decisions; the
env counts what each layer overrode (``info["gap_keeping"]``, ``info["vetoes"]``).
"""
from __future__ import annotations

import numpy as np
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from platoon.rewards import RewardConfig

INDEX = {name: k for k, name in DiscreteMetaAction.ACTIONS_ALL.items()}  # highway-env's meta-action -> its index
LANE_LEFT, IDLE, LANE_RIGHT = INDEX["LANE_LEFT"], INDEX["IDLE"], INDEX["LANE_RIGHT"]

class GapKeepingMDPVehicle(MDPVehicle):
    """An AV whose speed controller brakes, as IDM's interaction term would, when the vehicle ahead is too close.

    highway-env's ``MDPVehicle`` tracks its target speed with a proportional controller and nothing else: a follower
    whose predecessor brakes crashes unless its agent reacts within the 1 s decision period. This AV takes
        a = min(K_P (v* - v), a_max [1 - (s*(v, Δv) / d)²]),   s* = d_0 + v t_h + v Δv / (2 √(a_max b)),
    for the vehicle ahead in its lane and, during a lane change, in its target lane (as ``IDMVehicle.act`` looks
    at both), with IDM's a_max, b and d_0 (``IDMVehicle``) but the paper's time headway t_h = 1.2 s (``RewardConfig``)
    instead of IDM's 1.5 s, and without IDM's free-road term: the cap brakes inside the desired gap s*, and farther
    out it only limits hard acceleration (it is at most a_max = 3 m/s²), so a platoon at its 40-50 m spacing keeps
    its speed. The result is clipped at IDM's hardest braking, -6 m/s² (``IDMVehicle.ACC_MAX``), and a standing AV
    does not reverse. (Full IDM cannot hold any gap behind a leader at the
    follower's own target speed: its free-road term vanishes there, and the follower drops back.) With no vehicle
    ahead nothing changes. The meta-actions stay the agent's decisions: a longitudinal safety layer (named
    deviation, config key ``av_gap_keeping``).
    """

    COMFORT_ACC_MAX, COMFORT_ACC_MIN = IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN
    DISTANCE_WANTED, TIME_WANTED = IDMVehicle.DISTANCE_WANTED, RewardConfig.t_h
    desired_gap = IDMVehicle.desired_gap  # s*, with the constants above

    gap_kept = False  # whether the cap lowered the acceleration since the env last reset it (once per decision)

    def speed_control(self, target_speed: float) -> float:
        chosen = acceleration = super().speed_control(target_speed)
        for lane_index in dict.fromkeys((self.lane_index, self.target_lane_index)):
            front, _ = self.road.neighbour_vehicles(self, lane_index)
            if front is not None:
                d = max(self.lane_distance_to(front), 1e-3)
                # a <= a_max [1 - (s* / d)²]   (IDM's interaction term)
                acceleration = min(acceleration, self.COMFORT_ACC_MAX * (1 - (self.desired_gap(self, front) / d) ** 2))
        self.gap_kept |= acceleration < chosen
        # brake at most ACC_MAX = 6 m/s², as IDMVehicle does, and never into reverse
        return max(acceleration, -IDMVehicle.ACC_MAX, 0.0 if self.speed <= 0 else -np.inf)


SUPERVISOR_HORIZON = 1.0  # [s] how far ahead `supervise` predicts
SUPERVISOR_GAP = 2 * Vehicle.LENGTH  # [m] the closest centre-to-centre distance it allows in the target lane

def supervise(env, action: np.ndarray) -> np.ndarray:
    """The lateral part of [chen2021]'s priority-based safety supervisor: AV by AV in platoon order, a lane
    change that would bring the AV closer than SUPERVISOR_GAP to a vehicle in (or moving into) the target lane
    within SUPERVISOR_HORIZON, all at constant speed, is replaced by IDLE, the safest action here (keeping
    the lane). An allowed change claims its target lane for the AVs after it. (n_agents,) -> (n_agents,)"""
    if not np.isin(action, (LANE_LEFT, LANE_RIGHT)).any():
        return action  # most steps: nothing to check
    vehicles = env.road.vehicles
    x = np.array([v.position[0] for v in vehicles])
    speed = np.array([v.speed for v in vehicles])
    lane = np.array([v.lane_index[2] for v in vehicles])
    target = np.array([getattr(v, "target_lane_index", v.lane_index)[2] for v in vehicles])
    executed = action.copy()
    for k, av in enumerate(env.controlled_vehicles):
        i = vehicles.index(av)
        to = lane[i] + {LANE_LEFT: -1, LANE_RIGHT: 1}.get(int(action[k]), 0)
        if to == lane[i] or not 0 <= to < env.config["lanes_count"]:
            continue  # not a lane change (highway-env keeps the lane at the road's edge)
        others = np.flatnonzero(((lane == to) | (target == to)) & (np.arange(len(x)) != i))
        # Δx(t) = Δx0 + Δv t is linear: its smallest |Δx| over [0, T] is 0 if it changes sign, else at an end
        dx0 = x[others] - x[i]
        dx1 = dx0 + (speed[others] - speed[i]) * SUPERVISOR_HORIZON
        closest = np.where(np.sign(dx0) != np.sign(dx1), 0.0, np.minimum(np.abs(dx0), np.abs(dx1)))
        if (closest < SUPERVISOR_GAP).any():
            executed[k] = IDLE
        else:
            target[i] = to
    return executed


class AlongXLane(StraightLane):
    """highway-env's ``StraightLane`` for a lane along +x (direction exactly (1, 0), as ``straight_road_network``
    builds them), projecting a position on plain floats.

    highway-env projects every vehicle on its lanes many times a simulation step (its lane, its steering, its
    neighbours), each time with two numpy dot products on 2-vectors: s = (p - p_0) · (1, 0), lateral =
    (p - p_0) · (0, 1). Multiplying by exactly 1 or 0 and adding is exact, so s = x - x_0 and lateral = y - y_0 are the
    same floats (tested against ``StraightLane.local_coordinates``) at a fraction of the cost.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.direction.tolist() != [1.0, 0.0]:
            raise ValueError(f"AlongXLane runs along +x; this one's direction is {self.direction.tolist()}: use "
                             "highway-env's StraightLane")
        self.x0, self.y0 = self.start.tolist()

    def local_coordinates(self, position) -> tuple[float, float]:
        return float(position[0]) - self.x0, float(position[1]) - self.y0


def straight_road(lanes: int, speed_limit: float) -> RoadNetwork:
    """highway-env's ``RoadNetwork.straight_road_network(lanes, speed_limit=...)`` with `AlongXLane` lanes."""
    network = RoadNetwork.straight_road_network(lanes, speed_limit=speed_limit)
    for to_dict in network.graph.values():
        for row in to_dict.values():
            row[:] = [AlongXLane(lane.start, lane.end, lane.width, lane.line_types, lane.forbidden, lane.speed_limit,
                                 lane.priority) for lane in row]
    return network


class PlatoonRoad(Road):
    """highway-env's ``Road`` with its all-pairs collision check narrowed to pairs that can touch, and its
    neighbour search on plain floats on `AlongXLane` lanes.

    ``Road.step`` calls ``handle_collisions`` for every pair of vehicles; for a pair farther apart than the
    spherical pre-check of ``RoadObject._is_colliding`` (half diagonals plus the distance the first one covers in
    dt) that call does nothing. One numpy distance matrix finds the pairs within that reach (plus a 1 cm margin
    for rounding), and only those are handed to highway-env, in the same order, so the result is the same
    (tested against ``Road.step``).

    ``Road.neighbour_vehicles`` (every vehicle's leader and follower, many times a step) projects each vehicle on
    the lane through numpy calls on 2-vectors (a dot product, ``on_lane``). On an `AlongXLane` that projection is
    exact subtraction, s = x - x_0 and lateral = y - y_0, so the same loop on plain floats gives the same floats and
    the same neighbours, ties included; any other lane goes to highway-env (tested against
    ``Road.neighbour_vehicles``).
    """

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        lane = self.network.get_lane(lane_index) if lane_index else None
        if lane is None or self.neighbour_vehicles_connected_lanes or not isinstance(lane, AlongXLane):
            return super().neighbour_vehicles(vehicle, lane_index)
        x0, y0, half, length = lane.x0, lane.y0, lane.width / 2 + 1, lane.length
        s = vehicle.position[0].item() - x0
        s_front = s_rear = v_front = v_rear = None
        for v in self.vehicles + self.objects:
            if v is vehicle or isinstance(v, Landmark):
                continue
            x, y = v.position.tolist()
            s_v = x - x0
            # AbstractLane.on_lane with margin 1: |lateral| <= width / 2 + 1, -L <= s < length + L
            if not (abs(y - y0) <= half and -lane.VEHICLE_LENGTH <= s_v < length + lane.VEHICLE_LENGTH):
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear

    def step(self, dt: float) -> None:
        vehicles = self.vehicles
        for vehicle in vehicles:
            vehicle.step(dt)
        position = np.array([v.position for v in vehicles])  # (n, 2)
        half_diagonal = np.array([v.diagonal / 2 for v in vehicles])  # (n,)
        travel = np.array([abs(v.speed) * dt for v in vehicles])  # (n,) of the first vehicle of a pair
        dist = np.sqrt(((position[:, None, :] - position[None, :, :]) ** 2).sum(-1))  # (n, n)
        near = np.triu(dist <= half_diagonal[:, None] + half_diagonal[None, :] + travel[:, None] + 0.01, k=1)
        for i, j in zip(*np.nonzero(near)):
            vehicles[i].handle_collisions(vehicles[j], dt)
        for vehicle in vehicles:
            for other in self.objects:
                vehicle.handle_collisions(other, dt)
