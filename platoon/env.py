"""Step 3: the platoon-overtaking scene on highway-env (paper §2.1, §4, Table 1; docs/paper.md §4-5).

A straight two-lane highway. Four AVs (the agents, highway-env ``MDPVehicle`` driven by ``DiscreteMetaAction``:
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) start as a platoon in one lane; 1-4 HDVs (highway-env ``IDMVehicle``,
IDM longitudinal + MOBIL lane changes, randomised behaviour) drive ahead of and beside it. The agents must pass the
HDVs without crashing and stay a platoon.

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
  (the project's default scene, ``scenes.DEFAULT_ENV_CONFIG``, draws them at 15-20 m/s).
- d_headway is centre-to-centre to the nearest vehicle ahead in the agent's lane within 150 m ([chen2021]).
- The episode ends (terminated) when any AV crashes; ``info["agents_terminated"]`` says which AVs crashed.
- A platoon pass (``overtakes``) counts an HDV that started ahead of the rear AV and is now behind every AV, in
  either lane: a platoon that never changes lane scores on it when a slower HDV in the other lane drops behind.
  An own-lane overtake (``own_lane_overtakes``) counts only the HDVs that started in the platoon's lane: passing
  one needs a lane change (the platoon's, or the HDV's own MOBIL change).

The observation is `platoon.observation`'s, the safety layers and the road `platoon.vehicles`', the named scenes and
the checks of every key `platoon.scenes`'; the scripted platoon and hand-built scenes are `platoon.scripted`'s.
`rollout` plays one episode of any policy, the loop every other step calls.
"""
from __future__ import annotations

import os
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from platoon.observation import FastKinematicObservation, HighwayKinematicObservation, observation_space
from platoon.rewards import RewardConfig, agent_rewards, local_reward
from platoon.scenes import DENSITIES, check_config
from platoon.vehicles import GapKeepingMDPVehicle, PlatoonRoad, straight_road, supervise

ENV_ID = "platoon-overtaking-v0"
ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")  # §2.1.1, highway-env's DiscreteMetaAction order
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
TERMS = ("r_c", "r_os", "r_h", "r_f")  # collision, overtake/speed, time headway, following (step 2)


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
            network=straight_road(cfg["lanes_count"], speed_limit=30),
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
        self._decisions, self._vetoed = 0, np.zeros(n_av, dtype=bool)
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
        executed = supervise(self, action) if self.config["safety_supervisor"] else action
        self._vetoed = executed != action  # (n_agents,) the AVs whose lane change became IDLE
        self._stats["vetoes"] += int(self._vetoed.sum())
        action = executed  # info["action"] is what was executed
        for av in self.controlled_vehicles:
            av.gap_kept = False
        self._decisions += 1
        obs, reward, terminated, truncated, info = super().step(tuple(int(a) for a in action))
        return obs, reward, terminated, truncated, info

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
            # ... and which AVs they overrode on this decision (the learner's shield penalty reads these)
            "agents_vetoed": tuple(bool(v) for v in self._vetoed),
            "agents_gap_kept": tuple(bool(getattr(v, "gap_kept", False)) for v in self.controlled_vehicles),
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


class Step(NamedTuple):
    """One decision of an episode: what the platoon saw, did and got (`env.step`'s values)."""

    obs: np.ndarray        # (n_agents, V, 5) before the step
    action: np.ndarray     # (n_agents,) the policy's actions
    reward: float
    next_obs: np.ndarray   # (n_agents, V, 5) after it
    terminated: bool
    truncated: bool
    info: dict


def rollout(env: PlatoonOvertakingEnv, policy, seed: int | None, max_steps: int | None = None):
    """One episode of ``policy(env, obs) -> actions`` from ``env.reset(seed=seed)``, step by step: yields a `Step`
    per decision until the episode ends (a crash or the time limit) or after `max_steps` steps."""
    obs, _ = env.reset(seed=None if seed is None else int(seed))
    steps = 0
    while True:
        action = policy(env, obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        yield Step(obs, action, reward, next_obs, terminated, truncated, info)
        if terminated or truncated or steps == max_steps:
            return
        obs = next_obs


def record_frames(env: PlatoonOvertakingEnv, policy, steps: int = 100, every: int = 10,
                  seed: int | None = None) -> list[np.ndarray]:
    """Drive one episode of at most `steps` decisions with ``policy(env, obs) -> actions`` and keep the frame
    (H, W, 3) at the reset, after every ``every``-th decision and at the episode's end."""
    if env.render_mode != "rgb_array":
        raise ValueError(f"record_frames needs an env made with render_mode='rgb_array', got {env.render_mode!r}")
    frames = []

    def watched(env, obs):
        if not frames:
            frames.append(env.render())  # the scene at the reset, before the first decision
        return policy(env, obs)

    for t, step in enumerate(rollout(env, watched, seed, max_steps=steps), 1):
        if t % every == 0 or step.terminated or step.truncated:
            frames.append(env.render())
    return frames


def save_frame_strip(frames: list[np.ndarray], path) -> np.ndarray:
    """Stack frames top to bottom into one PNG at ``path``; returns the image (H * len(frames), W, 3)."""
    import matplotlib.pyplot as plt  # a dependency of highway-env

    if not frames:
        raise ValueError("no frames to save")
    strip = np.concatenate(frames, axis=0)
    plt.imsave(path, strip)
    return strip
