"""Step 3: the platoon-overtaking scene on highway-env (paper §2.1, §4, Table 1; docs/paper.md §4-5).

A straight two-lane highway. Four AVs (the agents, highway-env ``MDPVehicle`` driven by ``DiscreteMetaAction``:
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) start as a platoon in one lane; 1-4 HDVs (highway-env ``IDMVehicle``,
IDM longitudinal + MOBIL lane changes, randomised behaviour) drive ahead of and beside it. The agents must pass the
HDVs without crashing and stay a platoon.

Observation (§2.1.2): per agent a V x 5 matrix (presence, x, y, vx, vy) of the ego and its V-1 nearest vehicles
within 150 m, ahead and behind, relative to the ego, normalised and clipped to [-1, 1] exactly as highway-env's
``KinematicObservation`` does with ``see_behind=True`` and the ``features_range`` below. The ego row keeps
highway-env's convention (absolute values, then normalised). All agents: an array of shape (4, V, 5).
``fast_observation=True`` (default) computes it in numpy (``FastKinematicObservation``); ``False`` uses
highway-env's own pandas-based class with the same settings. The tests use highway-env as the oracle.

Reward (§3.1, Eq. 1, Eq. 9-13): the step-2 terms per agent with the paper's weights, then the local reward of
Eq. 1: each AV averages its reward with the AVs among its immediate front and rear vehicles in its own lane and in
the adjacent lane (HDVs carry no reward; [chen2021]). The scalar reward is the mean of the agents' local rewards.

Frequencies: the paper gives none. An episode is 100 decisions at ``policy_frequency`` = 1 Hz, i.e. 100 s of
driving, simulated at 5 Hz. A platoon of 4 with 40-50 m gaps is about 140 m long; an HDV up to 150 m ahead
driving at 20-25 m/s (the paper's scene), passed at 30 m/s (5-10 m/s faster), needs at most
(150 + 140 + 20) / 5 = 62 s: possible within 100 s, impossible within the 40 s that 2.5 Hz would give. (Several
HDVs, or two side by side blocking both lanes, take longer: the scripted platoon needs up to 70 s at low density
and up to 98 s at high density.)
5 Hz is enough for the physics: vehicles that can collide drive the same way, closing at most 10 m/s in the
paper's scene and 15 m/s in the default one (2-3 m per frame, under a 5 m car length), and highway-env's collision
test sweeps each polygon over v dt; lane changes stay stable (tested).

Decisions and deviations (docs/deviations.md):
- HDV target speeds are drawn below the AVs' top speed (``hdv_target_speed`` = 20-25 m/s) so overtaking pays
  (the project's default scene, ``DEFAULT_ENV_CONFIG`` below, draws them at 15-20 m/s).
- d_headway is centre-to-centre to the nearest vehicle ahead in the agent's lane within 150 m ([chen2021]).
- The episode ends (terminated) when any AV crashes; ``info["agents_terminated"]`` says which AVs crashed.
- A platoon pass (``overtakes``) counts an HDV that started ahead of the rear AV and is now behind every AV, in
  either lane: a platoon that never changes lane scores on it when a slower HDV in the other lane drops behind.
  An own-lane overtake (``own_lane_overtakes``) counts only the HDVs that started in the platoon's lane: passing
  one needs a lane change (the platoon's, or the HDV's own MOBIL change).

Scenes: ``make_env``'s own defaults (``default_config``) are the paper's scene. Two named scenes go on top of them,
the one source of truth for training (step 5's ``TrainConfig.env_config``, ``--preset``) and the PettingZoo
wrapper: ``DEFAULT_ENV_CONFIG``, the project's default scene (docs/deviations.md, deviation 17: HDVs at 15-20 m/s,
below the AVs' slowest speed; the AVs' gap keeping; [chen2021]'s penalty-only r_h), and ``PAPER_ENV_CONFIG``, the
paper's scene spelled out so that it stays reproducible if make_env's defaults change. ``scene_config(preset, **keys)``
gives one of them (by name, in ``SCENES``) with more keys on top.
"""
from __future__ import annotations

import copy
import os

import numpy as np
import gymnasium as gym
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import ObservationType
from highway_env.road.lane import AbstractLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from platoon.rewards import RewardConfig, agent_rewards, local_reward

ENV_ID = "platoon-overtaking-v0"
DENSITIES = {"low": (1, 2), "middle": (2, 3), "high": (3, 4)}  # Table 1: HDV count range per density
ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")  # §2.1.1, highway-env's DiscreteMetaAction order
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
TERMS = ("r_c", "r_os", "r_h", "r_f")  # collision, overtake/speed, time headway, following (step 2)
# The named scenes: keys on top of make_env's own defaults, which are the paper's (module docstring, "Scenes").
# The project's scene and reward (step 6's study, docs/deviations.md, deviation 17): HDVs slower than the AVs' slowest
# speed, AVs that keep a gap to the vehicle ahead, and [chen2021]'s penalty-only r_h; since step 6's first choice also
# the AVs flagged in the observation and the lateral safety supervisor (deviations 27, 29). Training's default.
DEFAULT_ENV_CONFIG = {"hdv_target_speed": [15.0, 20.0], "av_gap_keeping": True, "reward": {"penalty_only": True},
                      "av_flags": True, "safety_supervisor": True}
# The paper-literal scene: its HDV speeds, no AV safety layer, the literal r_h (the preset "paper").
PAPER_ENV_CONFIG = {"hdv_target_speed": [20.0, 25.0], "av_gap_keeping": False, "reward": {"penalty_only": False}}
SCENES = {"default": DEFAULT_ENV_CONFIG, "paper": PAPER_ENV_CONFIG}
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
    import math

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


class FastKinematicObservation(ObservationType):
    """highway-env's ``KinematicObservation`` (sorted, see_behind, relative, normalised, clipped) in numpy.

    For every agent at once: (n_agents, V, 5) float32. Same arithmetic in the same order as highway-env, so the
    result is equal, not just close; the Gymnasium space is the one highway-env's ``MultiAgentObservation`` of
    ``KinematicObservation`` would give, stacked.
    """

    def __init__(self, env: "PlatoonOvertakingEnv", vehicles_count: int, features_range: dict, perception: float,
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

    def __init__(self, env: "PlatoonOvertakingEnv", kinematics_config: dict):
        super().__init__(env)
        from highway_env.envs.common.observation import MultiAgentObservation

        self.inner = MultiAgentObservation(env, observation_config=kinematics_config)
        self.vehicles_count = kinematics_config["vehicles_count"]

    def space(self) -> spaces.Space:
        return observation_space(len(self.env.controlled_vehicles), self.vehicles_count)

    def observe(self) -> np.ndarray:
        return np.stack(self.inner.observe()).astype(np.float32)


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


class PlatoonRoad(Road):
    """highway-env's ``Road`` with its all-pairs collision check narrowed to pairs that can touch.

    ``Road.step`` calls ``handle_collisions`` for every pair of vehicles; for a pair farther apart than the
    spherical pre-check of ``RoadObject._is_colliding`` (half diagonals plus the distance the first one covers in
    dt) that call does nothing. One numpy distance matrix finds the pairs within that reach (plus a 1 cm margin
    for rounding), and only those are handed to highway-env, in the same order, so the result is the same
    (tested against ``Road.step``).
    """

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


def observation_space(n_agents: int, vehicles_count: int) -> spaces.Box:
    """(n_agents, V, 5) in [-1, 1]: presence, x, y, vx, vy after highway-env's normalisation and clipping."""
    return spaces.Box(low=-1.0, high=1.0, shape=(n_agents, vehicles_count, 5), dtype=np.float32)


class PlatoonOvertakingEnv(AbstractEnv):
    """Four AVs overtake 1-4 HDVs as a platoon on a straight two-lane road (see the module docstring)."""

    PERCEPTION_DISTANCE = 150.0  # [m] §2.1.2: vehicles within 150 m of the ego are observed

    @classmethod
    def default_config(cls) -> dict:
        """Every key of this env, with its meaning. Unknown keys are rejected by ``configure``."""
        config = super().default_config()
        config.update(
            {
                "density": "low",  # Table 1: "low" 1-2 HDVs, "middle" 2-3, "high" 3-4 (uniform draw per episode)
                "controlled_vehicles": 4,  # number of AVs in the platoon (agents)
                "lanes_count": 2,  # the paper's two-lane road
                "duration": 100,  # decision steps per episode (§3.1.4); truncated after it
                "policy_frequency": 1,  # [Hz] decisions per simulated second (see module docstring)
                "simulation_frequency": 5,  # [Hz] physics steps per simulated second
                "platoon_lane": 1,  # lane index the platoon starts in (0 = left lane, 1 = right lane)
                "platoon_start_x": 100.0,  # [m] longitudinal position of the rear AV at reset
                "platoon_speed": 25.0,  # [m/s] initial speed of every AV
                "platoon_gap": [40.0, 50.0],  # [m] centre-to-centre gap range inside the platoon (safety distance)
                "target_speeds": [20.0, 25.0, 30.0],  # [m/s] speeds FASTER/SLOWER step through (§4: 20-30 m/s)
                "hdv_speed": [20.0, 30.0],  # [m/s] HDV initial speed range (§4)
                "hdv_target_speed": [20.0, 25.0],  # [m/s] HDV desired speed range, below the AVs' top speed
                "hdv_ahead": [20.0, 150.0],  # [m] HDVs ahead of the leader: distance range in front of it
                "hdv_beside_share": 0.5,  # probability that an HDV in the other lane starts beside the platoon
                "hdv_min_gap": 20.0,  # [m] minimum centre-to-centre spawn gap between two vehicles in one lane
                "vehicles_count": 5,  # V: observed vehicles per agent, the ego included (§2.1.2's example: 5)
                "fast_observation": True,  # numpy observation (True) or highway-env's KinematicObservation (False)
                "terminate_on_crash": True,  # end the episode when any AV crashes
                "av_gap_keeping": False,  # AVs cap their acceleration at IDM's toward the vehicle ahead (a deviation)
                "av_flags": False,  # presence column -1 for observed AVs, 1 for HDVs (a deviation, 27)
                "team_reward": False,  # every AV gets the mean of all AVs' r_i, not Eq. 1's local reward (deviation)
                "safety_supervisor": False,  # unsafe lane changes become IDLE ([chen2021]'s supervisor; a deviation)
                "reward": RewardConfig(),  # step-2 constants and weights: a RewardConfig or a dict of its fields
            }
        )
        config["action"] = {"type": "MultiAgentAction", "action_config": {"type": "DiscreteMetaAction"}}
        config["observation"] = None  # built from the keys above in define_spaces
        config["screen_width"], config["screen_height"], config["scaling"] = 900, 150, 3.0
        config["centering_position"] = [0.5, 0.5]
        return config

    def configure(self, config: dict | None) -> None:
        unknown = sorted(set(config or {}) - set(self.default_config()))
        if unknown:
            raise KeyError(f"unknown config key(s) {unknown}; valid keys: {sorted(self.default_config())}")
        super().configure(config)
        if isinstance(self.config["reward"], dict):  # e.g. {"penalty_only": True} from JSON or a checkpoint
            self.config["reward"] = RewardConfig(**self.config["reward"])
        if not isinstance(self.config["reward"], RewardConfig):
            raise TypeError(f"config['reward'] must be a RewardConfig or a dict of its fields, "
                            f"got {type(self.config['reward']).__name__}")
        if self.config["density"] not in DENSITIES:
            raise ValueError(f"invalid density {self.config['density']!r}; valid densities: {list(DENSITIES)}")
        check_config(self.config)

    # ----- spaces -------------------------------------------------------------------------------------------
    def kinematics_config(self) -> dict:
        """highway-env's ``KinematicObservation`` settings that define the observation (both implementations)."""
        v_max = Vehicle.MAX_SPEED
        return {
            "type": "Kinematics",
            "vehicles_count": self.config["vehicles_count"],
            "features": ["presence", "x", "y", "vx", "vy"],
            "features_range": {
                "x": [-self.PERCEPTION_DISTANCE, self.PERCEPTION_DISTANCE],
                "y": [-AbstractLane.DEFAULT_WIDTH * self.config["lanes_count"],
                      AbstractLane.DEFAULT_WIDTH * self.config["lanes_count"]],
                "vx": [-2 * v_max, 2 * v_max],
                "vy": [-2 * v_max, 2 * v_max],
            },
            "absolute": False,
            "order": "sorted",
            "normalize": True,
            "clip": True,
            "see_behind": True,
        }

    def define_spaces(self) -> None:
        from highway_env.envs.common.action import action_factory

        kin = self.kinematics_config()
        self.config["action"]["action_config"]["target_speeds"] = list(self.config["target_speeds"])
        self.action_type = action_factory(self, self.config["action"])
        if self.config["fast_observation"]:
            self.observation_type = FastKinematicObservation(
                self, kin["vehicles_count"], kin["features_range"], self.PERCEPTION_DISTANCE, self.config["av_flags"])
        elif self.config["av_flags"]:
            raise ValueError("av_flags needs fast_observation=True (highway-env's observation has no AV flag)")
        else:
            self.observation_type = HighwayKinematicObservation(self, kin)
        n = self.config["controlled_vehicles"]
        self.observation_space = observation_space(n, kin["vehicles_count"])
        self.action_space = spaces.MultiDiscrete([len(ACTIONS)] * n)

    # ----- scene --------------------------------------------------------------------------------------------
    def _reset(self) -> None:
        cfg, rng = self.config, self.np_random
        self.road = PlatoonRoad(
            network=RoadNetwork.straight_road_network(cfg["lanes_count"], speed_limit=30),
            np_random=rng,
            record_history=cfg["show_trajectories"],
        )
        # The platoon, leader first: AV k+1 follows AV k (platoon order is fixed at spawn).
        lane = cfg["platoon_lane"]
        n_av = cfg["controlled_vehicles"]
        gaps = rng.uniform(*cfg["platoon_gap"], size=n_av - 1)
        xs = cfg["platoon_start_x"] + np.concatenate([np.cumsum(gaps[::-1])[::-1], [0.0]])  # leader first
        self.controlled_vehicles = []
        av_class = GapKeepingMDPVehicle if cfg["av_gap_keeping"] else MDPVehicle
        for x in xs:
            av = av_class(self.road, self.road.network.get_lane(("0", "1", lane)).position(x, 0),
                            speed=cfg["platoon_speed"], target_speeds=np.array(cfg["target_speeds"]))
            self.controlled_vehicles.append(av)
            self.road.vehicles.append(av)
        # HDVs: ahead of the leader in either lane, or beside the platoon in the other lane.
        lo, hi = DENSITIES[cfg["density"]]
        n_hdv = int(rng.integers(lo, hi + 1))
        taken = {i: [float(x) for x in xs] if i == lane else [] for i in range(cfg["lanes_count"])}
        self.hdvs = []
        for _ in range(n_hdv):
            for _attempt in range(100):
                hdv_lane = int(rng.integers(cfg["lanes_count"]))
                if hdv_lane != lane and rng.uniform() < cfg["hdv_beside_share"]:
                    x = rng.uniform(xs[-1], xs[0])
                else:
                    x = xs[0] + rng.uniform(*cfg["hdv_ahead"])
                if all(abs(x - other) >= cfg["hdv_min_gap"] for other in taken[hdv_lane]):
                    break
            else:
                raise RuntimeError("could not place the HDVs; widen hdv_ahead or lower hdv_min_gap")
            taken[hdv_lane].append(x)
            hdv = IDMVehicle(self.road, self.road.network.get_lane(("0", "1", hdv_lane)).position(x, 0),
                             speed=rng.uniform(*cfg["hdv_speed"]), target_speed=rng.uniform(*cfg["hdv_target_speed"]))
            hdv.randomize_behavior()
            self.hdvs.append(hdv)
            self.road.vehicles.append(hdv)
        self._decisions = 0
        self.mark_start()
        self._stats = {"steps": 0, "cohesive_steps": 0, "speed_sum": 0.0, "headway_violations": 0,
                       "collisions": 0, "cut_ins": 0, "beside_steps": 0, "vetoes": 0, "gap_keeping": 0}
        self._between = np.zeros(len(self.hdvs), dtype=bool)

    def mark_start(self) -> None:
        """Take the vehicles' current places as the episode's start, from which the pass counts are counted
        (``_reset`` calls it; a hand-built scene calls it again after placing its vehicles)."""
        self._av_start_x = np.array([v.position[0] for v in self.controlled_vehicles])
        self._hdv_start_x = np.array([h.position[0] for h in self.hdvs])
        self._hdv_start_ahead = self._hdv_start_x > self._av_start_x[-1]  # HDVs the platoon has to pass
        # of those, the HDVs that started in the platoon's (its leader's) lane: passing them takes a lane change
        lane = self.controlled_vehicles[0].lane_index[2]
        self._hdv_start_own_lane = self._hdv_start_ahead & (np.array([h.lane_index[2] for h in self.hdvs],
                                                                     dtype=int) == lane)

    # ----- step ---------------------------------------------------------------------------------------------
    def step(self, action):
        action = check_action(action, self.config["controlled_vehicles"])
        if self.config["safety_supervisor"]:
            executed = self.supervise(action)  # info["action"] is what was executed
            self._stats["vetoes"] += int((executed != action).sum())
            action = executed
        for av in self.controlled_vehicles:
            av.gap_kept = False
        self._decisions += 1
        obs, reward, terminated, truncated, info = super().step(tuple(int(a) for a in action))
        return obs, reward, terminated, truncated, info

    SUPERVISOR_HORIZON = 1.0  # [s] how far ahead `supervise` predicts
    SUPERVISOR_GAP = 2 * Vehicle.LENGTH  # [m] the closest centre-to-centre distance it allows in the target lane

    def supervise(self, action: np.ndarray) -> np.ndarray:
        """The lateral part of [chen2021]'s priority-based safety supervisor: AV by AV in platoon order, a lane
        change that would bring the AV closer than SUPERVISOR_GAP to a vehicle in (or moving into) the target lane
        within SUPERVISOR_HORIZON, all at constant speed, is replaced by IDLE, the safest action here (keeping
        the lane). An allowed change claims its target lane for the AVs after it. (n_agents,) -> (n_agents,)"""
        if not np.isin(action, (LANE_LEFT, LANE_RIGHT)).any():
            return action  # most steps: nothing to check
        vehicles = self.road.vehicles
        x = np.array([v.position[0] for v in vehicles])
        speed = np.array([v.speed for v in vehicles])
        lane = np.array([v.lane_index[2] for v in vehicles])
        target = np.array([getattr(v, "target_lane_index", v.lane_index)[2] for v in vehicles])
        executed = action.copy()
        for k, av in enumerate(self.controlled_vehicles):
            i = vehicles.index(av)
            to = lane[i] + {LANE_LEFT: -1, LANE_RIGHT: 1}.get(int(action[k]), 0)
            if to == lane[i] or not 0 <= to < self.config["lanes_count"]:
                continue  # not a lane change (highway-env keeps the lane at the road's edge)
            others = np.flatnonzero(((lane == to) | (target == to)) & (np.arange(len(x)) != i))
            # Δx(t) = Δx0 + Δv t is linear: its smallest |Δx| over [0, T] is 0 if it changes sign, else at an end
            dx0 = x[others] - x[i]
            dx1 = dx0 + (speed[others] - speed[i]) * self.SUPERVISOR_HORIZON
            closest = np.where(np.sign(dx0) != np.sign(dx1), 0.0, np.minimum(np.abs(dx0), np.abs(dx1)))
            if (closest < self.SUPERVISOR_GAP).any():
                executed[k] = IDLE
            else:
                target[i] = to
        return executed

    def _snapshot(self) -> dict:
        """Positions, speeds and lanes of the AVs and HDVs as arrays (the reward and metrics read these)."""
        avs, hdvs = self.controlled_vehicles, self.hdvs
        return {
            "av_x": np.array([v.position[0] for v in avs]),
            "av_speed": np.array([v.speed for v in avs]),
            "av_lane": np.array([v.lane_index[2] for v in avs]),
            "av_crashed": np.array([v.crashed for v in avs]),
            "hdv_x": np.array([v.position[0] for v in hdvs]),
            "hdv_lane": np.array([v.lane_index[2] for v in hdvs], dtype=int),
        }

    def _agent_terms(self, s: dict) -> dict:
        """The raw step-2 terms per agent, the total r_i and the local reward of Eq. 1."""
        rc: RewardConfig = self.config["reward"]
        x = np.concatenate([s["av_x"], s["hdv_x"]])  # all vehicles, AVs first
        lane = np.concatenate([s["av_lane"], s["hdv_lane"]])
        n_av = len(s["av_x"])
        # d_headway: nearest vehicle ahead in the ego's lane, centre to centre; inf when none (r_h uses the range)
        dx = x[None, :] - x[:n_av, None]  # (n_av, n) longitudinal distance from each AV to every vehicle
        ahead = (dx > 0) & (lane[None, :] == s["av_lane"][:, None]) & (dx < self.PERCEPTION_DISTANCE)
        d_headway = np.where(ahead, dx, np.inf).min(axis=1)
        # following: AV i and its predecessor i-1 in platoon order; the leader has none (inf -> r_f = 0)
        dx_pred = np.concatenate([[np.inf], s["av_x"][:-1] - s["av_x"][1:]])
        same_lane = np.concatenate([[False], s["av_lane"][:-1] == s["av_lane"][1:]])
        r = agent_rewards(s["av_speed"], s["av_crashed"], d_headway, dx_pred, same_lane, rc)
        if self.config["team_reward"]:  # the platoon's mean reward for every AV (a deviation from Eq. 1)
            r["local"] = np.full(n_av, float(np.mean(r["total"])))
        else:
            r["local"] = local_reward(r["total"], self.close_neighbours(x, lane, n_av))
        r["d_headway"] = d_headway
        return r

    @staticmethod
    def close_neighbours(x: np.ndarray, lane: np.ndarray, n_av: int) -> list[list[int]]:
        """Eq. 1's V_i minus the ego: the AVs among the immediate front and rear vehicles of AV i in its own lane
        and in the adjacent lane(s) ([chen2021]). ``x``, ``lane``: all vehicles, the n_av AVs first."""
        neighbours = []
        for i in range(n_av):
            close = set()
            for side in (lane[i] - 1, lane[i], lane[i] + 1):
                others = np.flatnonzero((lane == side) & (np.arange(len(x)) != i))
                dx = x[others] - x[i]
                for mask, pick in ((dx >= 0, np.argmin), (dx < 0, np.argmax)):
                    if mask.any():
                        j = others[mask][pick(dx[mask])]
                        if j < n_av:
                            close.add(int(j))
            neighbours.append(sorted(close))
        return neighbours

    def _reward(self, action) -> float:
        self._state = self._snapshot()  # read once per step; _info reuses it
        self._last = self._agent_terms(self._state)
        return float(np.mean(self._last["local"]))

    def _rewards(self, action) -> dict:
        return {k: self._last[k] for k in TERMS}

    def _is_terminated(self) -> bool:
        return bool(self.config["terminate_on_crash"] and any(v.crashed for v in self.controlled_vehicles))

    def _is_truncated(self) -> bool:
        return self._decisions >= self.config["duration"]

    def _info(self, obs, action=None) -> dict:
        if self._decisions == 0:  # reset: no reward computed yet
            self._state = self._snapshot()
            self._last = self._agent_terms(self._state)
        else:
            self._update_stats(self._state)
        s = self._state
        st = self._stats
        passed_by = s["hdv_x"][None, :] < s["av_x"][:, None]  # (n_av, n_hdv): HDV j is now behind AV i
        started_ahead = self._hdv_start_x[None, :] > self._av_start_x[:, None]
        steps = max(st["steps"], 1)
        return {
            "agents_rewards": tuple(float(r) for r in self._last["local"]),
            "agents_terminated": tuple(bool(c) for c in s["av_crashed"]),
            "rewards": {k: self._last[k].astype(float) for k in TERMS + ("total",)},
            "crashed": bool(s["av_crashed"].any()),
            "speeds": s["av_speed"],
            "lanes": s["av_lane"],
            "d_headway": self._last["d_headway"],
            "n_hdv": len(self.hdvs),
            "hdvs_to_pass": int(self._hdv_start_ahead.sum()),
            "overtakes": int((self._hdv_start_ahead & passed_by.all(axis=0)).sum()),
            "own_lane_to_pass": int(self._hdv_start_own_lane.sum()),
            "own_lane_overtakes": int((self._hdv_start_own_lane & passed_by.all(axis=0)).sum()),
            "overtakes_per_av": (started_ahead & passed_by).sum(axis=1),
            "cohesion": st["cohesive_steps"] / steps,
            "mean_speed": st["speed_sum"] / (steps * len(s["av_x"])),
            "headway_violations": st["headway_violations"],
            "collisions": st["collisions"],
            "cut_ins": st["cut_ins"],
            "beside_steps": st["beside_steps"],
            # the safety layers: lane changes the supervisor replaced by IDLE, AV-steps on which gap keeping braked
            "vetoes": st["vetoes"],
            "gap_keeping": st["gap_keeping"],
            "action": action,
        }

    def _update_stats(self, s: dict) -> None:
        st, rc = self._stats, self.config["reward"]
        st["steps"] += 1
        gaps = s["av_x"][:-1] - s["av_x"][1:]
        st["cohesive_steps"] += int((s["av_lane"] == s["av_lane"][0]).all() and (np.abs(gaps) <= 2 * rc.v_max).all())
        st["speed_sum"] += float(s["av_speed"].sum())
        # time headway d / v under t_h (1.2 s), counted per agent and step
        st["headway_violations"] += int((self._last["d_headway"] < rc.t_h * np.maximum(s["av_speed"], 1e-9)).sum())
        st["collisions"] += int(s["av_crashed"].sum())
        st["gap_keeping"] += sum(bool(getattr(v, "gap_kept", False)) for v in self.controlled_vehicles)
        # Fig. 2 cases: an HDV between two consecutive AVs in their shared lane (cut-in), an HDV beside the platoon
        lo, hi = s["av_x"][1:], s["av_x"][:-1]  # follower, predecessor
        pair_lane = np.where(s["av_lane"][1:] == s["av_lane"][:-1], s["av_lane"][1:], -1)
        between = ((s["hdv_x"][:, None] > lo) & (s["hdv_x"][:, None] < hi)
                   & (s["hdv_lane"][:, None] == pair_lane)).any(axis=1)
        st["cut_ins"] += int((between & ~self._between).sum())
        self._between = between
        inside = (s["hdv_x"] > s["av_x"].min()) & (s["hdv_x"] < s["av_x"].max())
        st["beside_steps"] += int((inside & (s["hdv_lane"][:, None] != s["av_lane"][None, :]).any(axis=1)).any())


def check_action(action, n_agents: int) -> np.ndarray:
    """A tuple, list or integer array of n_agents values in 0..4 -> int array; anything else raises."""
    expected = f"a tuple, list or integer array of {n_agents} actions, each in 0..{len(ACTIONS) - 1} {ACTIONS}"
    if isinstance(action, (str, bytes, dict)) or np.isscalar(action):
        raise TypeError(f"got {action!r}; expected {expected}")
    arr = np.asarray(action)
    if arr.shape != (n_agents,):
        raise ValueError(f"got an action of shape {arr.shape}; expected {expected}")
    if not np.issubdtype(arr.dtype, np.integer):
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(int)  # accept 1.0 for 1, but not 1.5
        else:
            raise TypeError(f"got actions of dtype {arr.dtype}; expected {expected}")
    if arr.min() < 0 or arr.max() >= len(ACTIONS):
        raise ValueError(f"got actions {arr.tolist()}; expected {expected}")
    return arr.astype(np.int64)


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


def make_env(density: str = "low", render_mode: str | None = None, **config) -> PlatoonOvertakingEnv:
    """The short way: ``make_env("middle", fast_observation=False)``; keys are those of ``default_config``.
    With render_mode "rgb_array" pygame draws offscreen; SDL's offscreen video driver (unless one is set) keeps it from
    probing for a display, which would print "error: XDG_RUNTIME_DIR is invalid" on a headless machine."""
    if render_mode == "rgb_array":
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    return gym.make(ENV_ID, config={"density": density, **config}, render_mode=render_mode).unwrapped


def register() -> None:
    """Register ``platoon-overtaking-v0`` with Gymnasium (done on ``import platoon.env``)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="platoon.env:PlatoonOvertakingEnv")


register()


def record_frames(env: PlatoonOvertakingEnv, policy=scripted_actions, steps: int = 100, every: int = 10,
                  seed: int | None = None) -> list[np.ndarray]:
    """Drive one episode with ``policy(env) -> actions`` and keep every ``every``-th rendered frame (H, W, 3)."""
    if env.render_mode != "rgb_array":
        raise ValueError(f"record_frames needs an env made with render_mode='rgb_array', got {env.render_mode!r}")
    env.reset(seed=seed)
    frames = [env.render()]
    for t in range(1, steps + 1):
        _, _, terminated, truncated, _ = env.step(policy(env))
        if t % every == 0 or terminated or truncated:
            frames.append(env.render())
        if terminated or truncated:
            break
    return frames


def save_frame_strip(frames: list[np.ndarray], path) -> np.ndarray:
    """Stack frames top to bottom into one PNG at ``path``; returns the image (H * len(frames), W, 3)."""
    import matplotlib.pyplot as plt  # a dependency of highway-env

    if not frames:
        raise ValueError("no frames to save")
    strip = np.concatenate(frames, axis=0)
    plt.imsave(path, strip)
    return strip
