"""Step 6, the study's cells as they were trained: each a name and the `TrainConfig` fields it sets (data only).

Read one group at a time: each asks one question from the same starting point. What each found is in
results/study/summary.md (`python -m platoon study --report`) and docs/results.md. Every cell explores as before
the exploration screen (`settings.BEFORE_SCREEN`) and has no demonstrations unless it names them, whatever
TrainConfig's defaults are today, so that the committed runs keep their meaning. A cell that sets a field the code
no longer has (`settings.REMOVED`) is read, never trained.
"""
from __future__ import annotations

from platoon.settings import BEFORE_SCREEN, merge

SLOW_HDVS = {"hdv_target_speed": [15.0, 20.0]}  # HDVs slower than the AVs' slowest speed (20 m/s)
PENALTY_ONLY = {"reward": {"penalty_only": True}}  # [chen2021]'s r_h = min(0, log(d / (t_h v)))
GAP_KEEPING = {"av_gap_keeping": True}  # AVs brake as IDM's interaction term does for the vehicle ahead
SCREEN_SCENE = {**SLOW_HDVS, **GAP_KEEPING, **PENALTY_ONLY}  # "default" in a cell's name: the scene of deviation 17
SUPERVISOR = {**SCREEN_SCENE, "safety_supervisor": True}
DQFD = {"demo_episodes": 20, "demo_pretrain_steps": 5_000, "demo_fraction": 0.25}
SB3_SETTINGS = {"loss": "huber", "reward_scale": 1.0, "network": "flat", "eps_decay_steps": 10_000}


def rf_weight(k: int) -> dict:
    """The screen scene's reward with r_f's weight w_f raised from 5 to 5k."""
    return {"reward": {"penalty_only": True, "weights": [200.0, 1.0, 4.0, 5.0 * k]}}


def default(**values) -> dict:
    """A cell of the second screen: the screen scene, 200 episodes, and `values`."""
    return {"episodes": 200, "env_config": SCREEN_SCENE, **values}


# The first screen: the scene, one deviation from the paper-literal one (make_env's defaults) at a time, 600 episodes.
SCENE_CELLS = {name: {"episodes": 600, "env_config": env_config} for name, env_config in {
    "paper-scene": {},  # make_env's defaults: the paper-literal scene
    "slow-hdvs": SLOW_HDVS,
    "penalty-rh": PENALTY_ONLY,
    "slow-hdvs+penalty-rh": {**SLOW_HDVS, **PENALTY_ONLY},
    "slow-hdvs+gap-keeping": {**SLOW_HDVS, **GAP_KEEPING},
    "slow-hdvs+penalty-rh+gap-keeping": {**SLOW_HDVS, **PENALTY_ONLY, **GAP_KEEPING},
    "slow-hdvs+penalty-rh+gap-keeping+rf-x4": {**SLOW_HDVS, **GAP_KEEPING, **rf_weight(4)},
    "slow-hdvs+penalty-rh+gap-keeping+rf-x10": {**SLOW_HDVS, **GAP_KEEPING, **rf_weight(10)},
}.items()}

# The second screen: the hyperparameters Alg. 1 leaves open, what the network sees, what it is paid, and help.
SECOND_SCREEN = {f"default+{name}": values for name, values in {
    "lr-1e-3": default(lr=1e-3),
    "target-period-200": default(target_period=200),
    "warmup-5000": default(warmup_steps=5000),
    "sigma0-0.25": default(sigma0=0.25, algo="noisynet"),
    "eps-decay-50": default(eps_decay_episodes=50, algo="madqn"),
    **{f"gamma-{g}+target-period-{n}": default(gamma=g, target_period=n)
       for g in (0.8, 0.9, 0.95, 0.99) for n in (50, 100, 500) if (g, n) != (0.99, 500)},
    "double": default(double=True),
    "dueling": default(dueling=True),
    "double+dueling": default(double=True, dueling=True),
    "sigma0-1": default(algo="noisynet", sigma0=1.0),
    "sigma0-2": default(algo="noisynet", sigma0=2.0),
    "noise-hold-10": default(algo="noisynet", noise_hold=10),
    "noise-hold-100": default(algo="noisynet", noise_hold=100),
    "shared-noise": default(algo="noisynet", per_agent_noise="shared"),
    "huber": default(algo="madqn", loss="huber"),
    "reward-scale-1": default(algo="madqn", reward_scale=1.0),
    "flat-mlp": default(algo="madqn", network="flat"),
    "eps-steps": default(algo="madqn", eps_decay_steps=10_000),
    "sb3-settings": default(algo="madqn", **SB3_SETTINGS),
    "av-flags": default(env_config={**SCREEN_SCENE, "av_flags": True}),
    "team-reward": default(env_config={**SCREEN_SCENE, "team_reward": True}),
    "vehicles-8": default(env_config={**SCREEN_SCENE, "vehicles_count": 8}),
    "supervisor": default(env_config=SUPERVISOR),
    "dqfd": default(**DQFD),
    "dqfd+supervisor": default(env_config=SUPERVISOR, **DQFD),
    "dqfd+av-flags": default(env_config={**SCREEN_SCENE, "av_flags": True}, **DQFD),
    "dqfd+av-flags+supervisor": default(env_config={**SUPERVISOR, "av_flags": True}, **DQFD),
}.items()}

# The finalist, the one cell of the second screen that learned, with a longer budget, more cohesion pay, and more
# of the demonstrations (a share of every minibatch, more episodes); CHOSEN became the default setting.
FINALIST = "default+dqfd+av-flags+supervisor"
CHOSEN = f"{FINALIST}+demos-100+demo-fraction-0.5"
FINALIST_CELLS = {f"{FINALIST}+{name}": merge(SECOND_SCREEN[FINALIST], values) for name, values in {
    "episodes-500": {"episodes": 500}, "episodes-1000": {"episodes": 1000},
    "rf-x4": {"env_config": rf_weight(4)},
    "demo-fraction-0.5": {"demo_fraction": 0.5}, "demos-50": {"demo_episodes": 50},
    "demo-fraction-0.75": {"demo_fraction": 0.75},
    "demos-50+demo-fraction-0.5": {"demo_episodes": 50, "demo_fraction": 0.5},
    "demos-50+demo-fraction-0.75": {"demo_episodes": 50, "demo_fraction": 0.75},
    "demos-100+demo-fraction-0.5": {"demo_episodes": 100, "demo_fraction": 0.5},
    "demos-100+demo-fraction-0.75": {"demo_episodes": 100, "demo_fraction": 0.75},
}.items()}

# The reference learner: SB3's DQN (`--learner sb3-dqn`) beside ours, in the screen scene, 200 episodes.
REFERENCE_LEARNER = {"reference-learner": default(algo="madqn")}

STUDY_CELLS = {name: {"demo_episodes": 0, **BEFORE_SCREEN, **values}
               for name, values in {**SCENE_CELLS, **SECOND_SCREEN, **FINALIST_CELLS, **REFERENCE_LEARNER}.items()}
