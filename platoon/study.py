"""Step 6: the sweep runner: a grid of training settings x seeds -> resumable runs on disk, in parallel.

A *cell* is a named dict of `TrainConfig` fields (its `env_config` holds `platoon.env` keys); a sweep trains every
cell for every seed, each run into `<out>/<cell>/seed<k>/`, then evaluates the trained network greedily on
`HELD_OUT_SEEDS`, env seeds that neither training (10^6 + ...) nor the periodic evaluation (`eval_seeds`) use.
A finished run folder holds

    config.json        the run's TrainConfig
    episodes.csv       one row per training episode, written as it goes
    evals.csv          the periodic greedy evaluations (the paper's Fig. 4)
    network.pt         the trained Q-network only (`python -m platoon evaluate --checkpoint .../network.pt`)
    untrained_eval.json  the same held-out evaluation of the network the run started from (`untrained_network`)
    pretrained.pt, pretrained_eval.json  with demonstrations: the network after DQfD pre-training and its evaluation
    final_eval.json    the held-out evaluation (the metrics of `evaluate`, and one value per episode) and the wall
                       time; written last

All are small enough to commit. While a run is unfinished its folder also holds `checkpoint.pt` (networks,
optimiser, replay buffer, RNG states: about 21 MB, git-ignored); it is deleted once `final_eval.json` is written.

Resuming: a second invocation skips finished runs and resumes unfinished ones from their last checkpoint (every
`checkpoint_every` episodes), so Ctrl-C loses at most the episodes since then. One process writes a run folder at
a time (`platoon.runs.RunLock`), and the workers of a sweep die with it (`worker_pool`). Every input is checked
before any work starts: an unknown key, density or algo, an empty seed list, or an output folder that holds a run
of other settings is a one-line error and nothing is written.

Has it learned? A trained network is read against the trivial platoons of its own scene: each
constant platoon (every AV on one meta-action, every step), and its own untrained and (with demonstrations)
pre-trained networks. `references` caches the reference platoons per scene in `<out>/references.json`; `complete`
brings finished runs' evaluation files up to date. `learned_test`: a cell has learned only if its held-out return
beats the best constant platoon and the better of its seeds' untrained and pre-trained networks, scene by scene,
with the Student-t 95% interval over training seeds of the per-seed difference above 0 (`t_interval`).

Backends: `process` (default) runs one worker process per core on this machine; `ray` sends each run as a task to
a Ray cluster (`address=None` starts a local one): each task trains in a scratch folder of its node and returns the
run's small files, which this driver writes into its own `<out>`. Ray is optional (`requirements-ray.txt`).
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from platoon.env import DEFAULT_ENV_CONFIG, DENSITIES, make_env
from platoon.evaluation import (EPISODE_FIELDS, EVAL_METRICS, HELD_OUT_SEEDS, REFERENCE_POLICIES, evaluate,
                                greedy_policy, play, reference_policy, summarise_episodes)
from platoon.madqn import TrainConfig, load_network, train, untrained_network
from platoon.runs import (BEFORE_SCREEN, EVAL_FIELDS, PRESETS, REMOVED, RunFileError, RunLock, merge, read_json,
                          removed_variants, with_defaults, write_atomically, write_json)

RUN_FILES = ("config.json", "episodes.csv", "evals.csv", "final_eval.json", "network.pt", "untrained_eval.json",
             "pretrained.pt", "pretrained_eval.json")
BACKENDS = ("process", "ray")
@dataclass(frozen=True)
class Run:
    """One training run of a sweep: a cell's settings with one seed, and the folder it lives in."""

    cell: str
    seed: int
    config: TrainConfig
    folder: Path
    learner: str = "platoon"
    """"platoon" (this repo's `train`) or "sb3-dqn" (Stable-Baselines3's DQN, `platoon.sb3_learner`)."""
    retired: tuple = ()
    """(field, value) pairs of a variant the code no longer has (`platoon.runs.REMOVED`): read, not trained."""
    scenes: tuple = HELD_OUT_SEEDS
    """the env seeds of its held-out evaluation (final_eval.json and the files beside it)"""


def _comparable(config: dict) -> dict:
    """The settings that make two runs the same run: all but the budget, and the DQfD fields of a run without
    demonstrations (they do nothing there)."""
    config = json.loads(json.dumps(config))
    unused = set() if config["demo_episodes"] else {k for k in config if k.startswith("demo_")} - {"demo_episodes"}
    return {k: v for k, v in config.items() if k != "episodes" and k not in unused}


def plan(cells: dict[str, dict], seeds, out: str | os.PathLike, overrides: dict | None = None,
         learner: str = "platoon", scenes=HELD_OUT_SEEDS) -> list[Run]:
    """Every (cell, seed) run, held out on env seeds `scenes`, every input checked first; raise ValueError/KeyError
    with a one-line message. A cell that sets a field the code no longer has (`platoon.runs.REMOVED`) plans runs
    that are read, not trained."""
    if learner not in ("platoon", "sb3-dqn"):
        raise ValueError(f"unknown learner {learner!r}; valid: platoon, sb3-dqn")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no seeds given; give at least one, e.g. --seeds 0-4")
    if not cells:
        raise ValueError("no cells given")
    out, runs, scenes = Path(out), [], tuple(int(s) for s in scenes)
    if not scenes:
        raise ValueError("no held-out scenes given; give at least one env seed")
    for name, values in cells.items():
        for seed in seeds:
            merged = {**merge(values, overrides), "seed": seed}
            retired = tuple(sorted(removed_variants(merged).items()))
            config = TrainConfig.from_dict({k: v for k, v in merged.items() if k not in REMOVED})
            if set(config.eval_seeds) & set(scenes):
                raise ValueError(f"cell {name!r}: eval_seeds overlap the held-out scenes {scenes[0]}-{scenes[-1]}")
            make_env(config.density, **config.env_config)  # unknown env keys or values raise here, not mid-sweep
            if learner == "sb3-dqn" and config.algo != "madqn":
                raise ValueError(f"cell {name!r}: the sb3-dqn learner is ε-greedy DQN; give algo madqn")
            run = Run(name, seed, config, out / name / f"seed{seed}", learner, retired, scenes)
            saved = run.folder / "config.json"
            before = _comparable(with_defaults(read_json(saved), asdict(TrainConfig()))) if saved.exists() else None
            if before is not None and before != _comparable(asdict(config)):
                raise ValueError(f"{run.folder} holds a run of other settings; use another --out folder, or "
                                 "delete that run to start it over")
            runs.append(run)
    return runs


def is_done(run: Run) -> bool:
    return (run.folder / "final_eval.json").exists()


def read_eval(path: str | os.PathLike) -> dict:
    """An evaluation file (final_eval.json and the files beside it), checked: its mean return a finite number, its
    per-episode records lists of numbers; RunFileError naming the file otherwise."""
    return read_json(path, numbers=("mean_return",), lists=("returns", "seeds", "eval_seeds"))


def final_eval(run: Run) -> dict:
    """A finished run's held-out evaluation (its final_eval.json)."""
    return read_eval(run.folder / "final_eval.json")


def untrained_eval(run: Run) -> dict:
    """A finished run's held-out evaluation of the network it started from (its untrained_eval.json)."""
    return read_eval(run.folder / "untrained_eval.json")


def pretrained_eval(run: Run) -> dict | None:
    """A finished run's held-out evaluation of its network after DQfD pre-training (pretrained_eval.json), the
    network imitation alone gave; None for a run without demonstrations (or one trained before it was saved)."""
    path = run.folder / "pretrained_eval.json"
    return read_eval(path) if path.exists() else None


def run_one(run: Run) -> dict:
    """Train (or resume) one run, evaluate it, its untrained network and (with demonstrations) its pre-trained one
    on `run.scenes`, write its files (the only writer of its folder: `RunLock`); -> its final_eval dict."""
    with RunLock(run.folder):
        return _train_and_evaluate(run)


def _train_and_evaluate(run: Run) -> dict:
    torch.set_num_threads(run.config.torch_threads)
    start = time.perf_counter()
    result = train(run.config, run.folder, progress=False)
    held_out = lambda q_net: evaluate(greedy_policy(q_net), run.config.density, run.scenes,  # noqa: E731
                                      run.config.env_config) | {"eval_seeds": list(run.scenes)}
    metrics = held_out(result["q_net"]) | {
        "cell": run.cell, "seed": run.seed, "training_crashes": sum(row["crashed"] for row in result["episodes"]),
        "train_wall_s": result["episodes"][-1]["wall_s"], "this_call_s": round(time.perf_counter() - start, 1)}
    write_atomically(run.folder / "network.pt", {"config": asdict(run.config), "q_net": result["q_net"].state_dict()})
    write_json(run.folder / "untrained_eval.json", held_out(untrained_network(run.config)))
    if (run.folder / "pretrained.pt").exists():
        write_json(run.folder / "pretrained_eval.json", held_out(load_network(run.folder / "pretrained.pt")[0]))
    write_json(run.folder / "final_eval.json", metrics)  # written last: its presence marks the run as finished
    (run.folder / "checkpoint.pt").unlink(missing_ok=True)
    return metrics


# ----- evaluations in parallel: reference platoons, untrained and trained networks ------------------------------
@dataclass(frozen=True)
class Job:
    """One greedy evaluation: `policy` (a REFERENCE_POLICIES name, "untrained" with a run's `config`, or "network"
    with a network.pt `path`) in a scene, on env seeds."""

    policy: str
    density: str
    env_config: dict
    seeds: tuple[int, ...] = HELD_OUT_SEEDS
    config: dict | None = None
    path: str | None = None


def _play(job: Job) -> list[dict]:
    torch.set_num_threads(1)
    if job.policy == "untrained":
        policy = greedy_policy(untrained_network(TrainConfig.from_dict(job.config)))
    elif job.policy == "network":
        policy = greedy_policy(load_network(job.path)[0])
    elif job.policy in ("sb3", "sb3-untrained"):  # an SB3 run's trained model (its weights only) or its initial one
        from platoon.sb3_learner import build, load_model, policy_of

        config = TrainConfig.from_dict(job.config)
        policy = policy_of(load_model(job.path, config) if job.policy == "sb3" else build(config)[0])
    else:
        policy = reference_policy(job.policy)
    return play(policy, job.density, job.seeds, job.env_config)


def play_all(jobs: list[Job], workers: int | None = None, progress: bool = True) -> Iterator[list[dict]]:
    """`play` every job, in worker processes (default: one per core) -> each job's per-episode rows, in order, as
    they finish, so a caller that saves each one loses nothing finished to a crash or Ctrl-C."""
    from tqdm import tqdm

    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(jobs) <= 1:
        yield from (_play(job) for job in tqdm(jobs, desc="evaluate", unit="job", disable=not progress or not jobs))
        return
    pool = worker_pool(min(workers, len(jobs)))
    try:
        yield from tqdm(pool.map(_play, jobs), total=len(jobs), desc="evaluate", unit="job", disable=not progress)
    finally:  # a caller that stops early (an error) does not wait for the jobs not yet started
        pool.shutdown(cancel_futures=True)


SAFETY_LAYERS_OFF = {"safety_supervisor": False, "av_gap_keeping": False}  # the unshielded scene's keys


def unshielded(env_config: dict) -> dict | None:
    """A scene's env_config with both safety layers off, or None where neither is on (nothing to take off)."""
    if not any(env_config.get(k) for k in SAFETY_LAYERS_OFF):
        return None
    return {**env_config, **SAFETY_LAYERS_OFF}


def _stale(metrics: dict | None) -> bool:
    return metrics is None or not set(EVAL_METRICS) | set(EPISODE_FIELDS) <= set(metrics)


def complete(runs: list[Run], workers: int | None = None, progress: bool = True, shields: bool = False) -> int:
    """Bring the finished runs' evaluations up to date -> how many runs it changed. Each of final_eval.json (from
    network.pt, or an SB3 run's sb3_model.zip), untrained_eval.json (from the config; an SB3 run's initial model)
    and pretrained_eval.json (from pretrained.pt, where there is one) that is missing, or lacks a metric or
    per-episode field `evaluate` now reports, is evaluated on the run's eval_seeds; the metrics it had must come
    out the same (else RuntimeError), and nothing is written until all of them have. A run whose
    network is not kept is left as it is (but gets a missing untrained_eval.json), and so is a file whose network
    is not kept. With `shields`, each also gets "unshielded": the same evaluation with both safety layers off
    (`unshielded`), where the run's scene has one on."""
    jobs, todo = [], []
    for run in (r for r in runs if is_done(r) and not r.retired):
        seeds = tuple(final_eval(run).get("eval_seeds", HELD_OUT_SEEDS))
        sb3, scene, config = run.learner == "sb3-dqn", (run.config.density, run.config.env_config), asdict(run.config)
        sources = {"final_eval.json": Job("sb3" if sb3 else "network", *scene, seeds, config,
                                          path=str(run.folder / ("sb3_model.zip" if sb3 else "network.pt"))),
                   "untrained_eval.json": Job("sb3-untrained" if sb3 else "untrained", *scene, seeds, config),
                   "pretrained_eval.json": Job("network", *scene, seeds, path=str(run.folder / "pretrained.pt"))}
        kept = Path(sources["final_eval.json"].path).exists()
        for name, job in sources.items():
            path = run.folder / name
            # a run whose network is not kept stays as it is (but gets a missing untrained_eval.json)
            if (not kept and path.exists()) or (job.path is not None and not Path(job.path).exists()):
                continue
            saved = read_eval(path) if path.exists() else None
            if _stale(saved):
                jobs.append(job)
                todo.append((run, name, None))
            twin = unshielded(run.config.env_config)
            if shields and twin is not None and _stale((saved or {}).get("unshielded")):
                jobs.append(Job(job.policy, job.density, twin, seeds, job.config, job.path))
                todo.append((run, name, "unshielded"))
    # the re-evaluations first, all checked before any is written; then the unshielded twins, each written as it
    # finishes, so that a crash keeps the finished ones
    order = sorted(range(len(todo)), key=lambda i: todo[i][2] is not None)
    todo, jobs, checked = [todo[i] for i in order], [jobs[i] for i in order], sum(k is None for _, _, k in todo)
    updated = {}  # path -> its new content, not yet written
    for i, ((run, name, key), rows) in enumerate(zip(todo, play_all(jobs, workers, progress))):
        path = run.folder / name
        base = updated.get(path) or (read_eval(path) if path.exists() else {"eval_seeds": [r["seed"] for r in rows]})
        metrics = summarise_episodes(rows)
        if key is None:
            drift = {k: (base[k], v) for k, v in metrics.items()
                     if k in EVAL_METRICS and k in base and abs(v - base[k]) > 1e-9 * (1 + abs(v))}
            if drift:
                raise RuntimeError(f"{run.folder}: its network no longer gives its {name} "
                                   f"({', '.join(f'{k}: {a} then, {b} now' for k, (a, b) in drift.items())}); "
                                   "nothing was rewritten")
            base |= metrics
        else:
            base[key] = metrics
        updated[path] = base
        if i + 1 >= checked:  # every re-evaluation has come out as its file said
            for done, content in updated.items():
                write_json(done, content)
            updated = {}
    return len({run.folder for run, _, _ in todo})


def _die_with_parent(parent: int) -> None:
    """A pool worker's start: a thread that ends the worker as soon as its parent is gone, so that a sweep killed
    by SIGKILL (which it cannot catch) leaves no worker training on beside its rerun."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="die-with-parent").start()


def worker_pool(workers: int):
    """A pool of `workers` fresh processes (spawned: no state copied from this one) that die with this process."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    return ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_die_with_parent,
                               initargs=(os.getpid(),))


def _run_and_return_files(run: Run) -> dict[str, bytes]:
    """A Ray task: run_one in a scratch folder of the worker's node, then the run's small files as bytes, for the
    driver to write on its own disk (the driver's folder need not exist on a worker). The scratch folder keeps the
    checkpoint, so an interrupted run resumes when the same node runs it again; elsewhere it starts over."""
    import hashlib
    import tempfile
    from dataclasses import replace

    key = hashlib.sha256(str(run.folder.resolve()).encode()).hexdigest()[:16]
    scratch = replace(run, folder=Path(tempfile.gettempdir()) / "platoon-ray" / key)
    runner(scratch)(scratch)
    return {name: (scratch.folder / name).read_bytes() for name in (*RUN_FILES, "sb3_model.zip")
            if (scratch.folder / name).exists()}


def runner(run: Run):
    """The function that trains and evaluates a run: `run_one`, or `sb3_learner.run_sb3` for the SB3 learner."""
    if run.learner == "sb3-dqn":
        from platoon.sb3_learner import run_sb3

        return run_sb3
    return run_one


def sweep(runs: list[Run], workers: int | None = None, backend: str = "process", address: str | None = None,
          progress: bool = True) -> list[dict]:
    """Run every unfinished run (finished ones are skipped; runs of retired variants are left out, in one line)
    -> the final_eval dicts of the finished runs, in order."""
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    workers = workers or os.cpu_count() or 1
    todo = [r for r in runs if not is_done(r)]
    retired = sorted({r.cell for r in todo if r.retired})
    if retired:  # variants the code no longer has: their finished runs are read, no new ones are trained
        print(f"leaving out {len(retired)} cell(s) of variants the code no longer has (their finished runs are "
              f"read by --report, none is trained): {', '.join(retired)}", flush=True)
        todo = [r for r in todo if not r.retired]
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc="sweep", unit="run", disable=not progress)
    try:
        if backend == "process" and todo:
            from concurrent.futures import as_completed

            pool = worker_pool(min(workers, len(todo)))
            try:
                for future in as_completed([pool.submit(runner(r), r) for r in todo]):
                    future.result()
                    bar.update(1)
            except BaseException:  # Ctrl-C or a failed run: start nothing new; runs resume from their checkpoints
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown()
        elif backend == "ray" and todo:
            import ray

            if not ray.is_initialized():
                ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                         log_to_driver=False)
            task = ray.remote(num_cpus=1)(_run_and_return_files)
            pending = {task.remote(r): r for r in todo}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                run = pending.pop(ready[0])
                run.folder.mkdir(parents=True, exist_ok=True)
                for name, data in ray.get(ready[0]).items():
                    (run.folder / name).write_bytes(data)
                bar.update(1)
    finally:
        bar.close()
    return [final_eval(r) for r in runs if is_done(r)]


# ----- the study of step 6: what makes a platoon learn to overtake --------------------------------------------
SLOW_HDVS = {"hdv_target_speed": [15.0, 20.0]}  # HDVs slower than the AVs' slowest speed (20 m/s)
PENALTY_ONLY = {"reward": {"penalty_only": True}}  # [chen2021]'s r_h = min(0, log(d / (t_h v)))
GAP_KEEPING = {"av_gap_keeping": True}  # AVs brake as IDM's interaction term does for the vehicle ahead
# The screening cells: deviations from the paper-literal scene (make_env's defaults, env_config {}), 600 episodes.
STUDY_CELLS = {name: {"episodes": 600, "env_config": env_config} for name, env_config in {
    "today": {},
    "slow-hdvs": SLOW_HDVS,
    "penalty-rh": PENALTY_ONLY,
    "slow-hdvs+penalty-rh": {**SLOW_HDVS, **PENALTY_ONLY},
    "slow-hdvs+gap-keeping": {**SLOW_HDVS, **GAP_KEEPING},
    "slow-hdvs+penalty-rh+gap-keeping": {**SLOW_HDVS, **PENALTY_ONLY, **GAP_KEEPING},
    # r_f's weight w_f raised from 5 to 20 and to 50: does paying more for following hold the platoon together?
    **{f"slow-hdvs+penalty-rh+gap-keeping+rf-x{k}": {
        **SLOW_HDVS, **GAP_KEEPING, "reward": {"penalty_only": True, "weights": [200.0, 1.0, 4.0, 5.0 * k]}}
       for k in (4, 10)},
}.items()}
# "default" in a cell's name is the default setting before step 6's first choice, frozen here so that the committed
# cells keep their meaning when the defaults change: the scene of docs/deviations.md deviation 17, no demonstrations.
SCREEN_SCENE = {"hdv_target_speed": [15.0, 20.0], "av_gap_keeping": True, "reward": {"penalty_only": True}}
# The hyperparameters Alg. 1 leaves open, one at a time from the default setting (SCREEN_SCENE, 200 episodes).
STUDY_CELLS |= {f"default+{name}": {"episodes": 200, "env_config": SCREEN_SCENE, **values} for name, values in {
    "lr-1e-3": {"lr": 1e-3},                      # lr 5e-4 -> 1e-3 ([chen2021]'s)
    "target-period-200": {"target_period": 200},  # N⁻ 500 -> 200 env steps
    "warmup-5000": {"warmup_steps": 5000},        # warm-up 1000 -> 5000 env steps (about 50 episodes)
    "sigma0-0.25": {"sigma0": 0.25, "algo": "noisynet"},          # NoisyNet's σ0 0.5 -> 0.25
    "eps-decay-50": {"eps_decay_episodes": 50, "algo": "madqn"},  # MADQN's ε at its floor after 50 episodes, not 100
}.items()}
# The second screen, first factor: the discount γ and the target period N⁻, from the default setting (200 episodes).
# highway-env's own DQN example uses γ 0.8 and a target update every 50 steps; the default (0.99, 500) is the
# comparison's runs and is not repeated here.
STUDY_CELLS |= {f"default+gamma-{g}+target-period-{n}": {"episodes": 200, "env_config": SCREEN_SCENE,
                                                          "gamma": g, "target_period": n}
                for g in (0.8, 0.9, 0.95, 0.99) for n in (50, 100, 500) if (g, n) != (0.99, 500)}
# The second screen: Rainbow's parts beside NoisyNet (docs/deviations.md deviations 19-20): double DQN targets, a
# dueling head, both.
STUDY_CELLS |= {f"default+{name}": {"episodes": 200, "env_config": SCREEN_SCENE, **values} for name, values in {
    "double": {"double": True}, "dueling": {"dueling": True}, "double+dueling": {"double": True, "dueling": True},
}.items()}
# The second screen: exploration that commits (docs/deviations.md deviations 22-23 where they leave Alg. 1): more noise
# (σ0 1 and 2), each acting sample held for 10 steps or a whole episode, one sample shared by the whole platoon.
STUDY_CELLS |= {f"default+{name}": {"episodes": 200, "env_config": SCREEN_SCENE, "algo": "noisynet", **values}
                for name, values in {
    "sigma0-1": {"sigma0": 1.0}, "sigma0-2": {"sigma0": 2.0}, "noise-hold-10": {"noise_hold": 10},
    "noise-hold-100": {"noise_hold": 100}, "shared-noise": {"per_agent_noise": "shared"},
}.items()}
# The second screen: our MADQN moved toward SB3's DQN one difference at a time (docs/deviations.md deviations 24-26),
# and all together.
SB3_SETTINGS = {"loss": "huber", "reward_scale": 1.0, "network": "flat", "eps_decay_steps": 10_000}
STUDY_CELLS |= {f"default+{name}": {"episodes": 200, "env_config": SCREEN_SCENE, "algo": "madqn", **values}
                for name, values in {
    "huber": {"loss": "huber"}, "reward-scale-1": {"reward_scale": 1.0}, "flat-mlp": {"network": "flat"},
    "eps-steps": {"eps_decay_steps": 10_000}, "sb3-settings": SB3_SETTINGS,
}.items()}
# The second screen: what an agent sees and what it is paid (docs/deviations.md deviations 27-28): which observed
# vehicles are AVs; the team reward (the mean over all AVs) instead of Eq. 1's local reward.
STUDY_CELLS |= {f"default+{name}": {"episodes": 200, "env_config": {**SCREEN_SCENE, key: True}}
                for name, key in {"av-flags": "av_flags", "team-reward": "team_reward"}.items()}
# The second screen: V = 8 observed vehicles (the ego and its 7 nearest).
STUDY_CELLS |= {"default+vehicles-8": {"episodes": 200, "env_config": {**SCREEN_SCENE, "vehicles_count": 8}}}
# The second screen: a lateral safety supervisor after [chen2021]'s (docs/deviations.md deviation 29), and learning from
# demonstrations, DQfD (Hester et al. 2018; docs/deviations.md deviation 30): 20 scripted-platoon episodes kept in
# replay, a large-margin loss and 5,000 pre-training steps; alone, with the supervisor, with the AV flags, and with
# both.
SUPERVISOR = {**SCREEN_SCENE, "safety_supervisor": True}
DQFD = {"demo_episodes": 20, "demo_pretrain_steps": 5_000, "demo_fraction": 0.25}
STUDY_CELLS |= {f"default+{name}": {"episodes": 200, **values} for name, values in {
    "supervisor": {"env_config": SUPERVISOR},
    "dqfd": {"env_config": SCREEN_SCENE, **DQFD},
    "dqfd+supervisor": {"env_config": SUPERVISOR, **DQFD},
    "dqfd+av-flags": {"env_config": {**SCREEN_SCENE, "av_flags": True}, **DQFD},
    "dqfd+av-flags+supervisor": {"env_config": {**SUPERVISOR, "av_flags": True}, **DQFD},
}.items()}
# After the choice: the one cell of the screen that learned (the default setting until `CHOSEN`), trained for 500
# and 1000 episodes (the budget), with r_f's weight w_f x 4 (cohesion), and with more of the demonstrations: half
# or three quarters of every minibatch, 50 or 100 demonstration episodes instead of 20, or both; at high density,
# where the second choice does not learn, 100 episodes with three quarters (does more imitation get there?).
FINALIST = "default+dqfd+av-flags+supervisor"
STUDY_CELLS |= {f"{FINALIST}+{name}": merge(STUDY_CELLS[FINALIST], values) for name, values in {
    "episodes-500": {"episodes": 500}, "episodes-1000": {"episodes": 1000},
    "rf-x4": {"env_config": {"reward": {"penalty_only": True, "weights": [200.0, 1.0, 4.0, 20.0]}}},
    "demo-fraction-0.5": {"demo_fraction": 0.5}, "demos-50": {"demo_episodes": 50},
    "demo-fraction-0.75": {"demo_fraction": 0.75},
    "demos-50+demo-fraction-0.5": {"demo_episodes": 50, "demo_fraction": 0.5},
    "demos-50+demo-fraction-0.75": {"demo_episodes": 50, "demo_fraction": 0.75},
    "demos-100+demo-fraction-0.5": {"demo_episodes": 100, "demo_fraction": 0.5},
    "demos-100+demo-fraction-0.75": {"demo_episodes": 100, "demo_fraction": 0.75},  # a high-density probe
}.items()}
# Step 6's second choice, the default setting since (TrainConfig's demo_episodes and demo_fraction): no cell met the
# whole target, and this one learns the most (docs/results.md, "The second choice").
CHOSEN = f"{FINALIST}+demos-100+demo-fraction-0.5"
# The reference learner: SB3's DQN (`--learner sb3-dqn`) beside ours, in the scene the screen started from
# (the default before step 6's first choice), 200 episodes.
STUDY_CELLS |= {"reference-learner": {"episodes": 200, "algo": "madqn", "env_config": SCREEN_SCENE}}
# Every cell that names no demonstrations has none, and every cell explores as before the exploration screen
# (runs.BEFORE_SCREEN, where it sets no value of its own), whatever TrainConfig's defaults.
STUDY_CELLS = {name: {"demo_episodes": 0, **BEFORE_SCREEN, **values} for name, values in STUDY_CELLS.items()}
METRICS = ("collision_rate", "overtake_rate", "mean_overtakes", "own_lane_overtake_rate", "mean_own_lane_overtakes",
           "cohesion", "mean_speed", "mean_return")
# The table headings of the pass counts, named for what they count (`summarise_episodes`).
LABELS = {"overtake_rate": "passed-all rate (any lane)", "mean_overtakes": "HDVs passed (any lane)",
          "own_lane_overtake_rate": "own-lane overtake rate", "mean_own_lane_overtakes": "own-lane overtakes"}


def grid(cells: dict[str, dict], densities=("low",), algos=("noisynet",)) -> dict[str, dict]:
    """Every cell at every density with every algorithm (a cell that names its algo: with that one only), named
    `<density>-<algo>-<cell>`."""
    return {f"{d}-{a}-{name}": {**values, "density": d, "algo": a}
            for name, values in cells.items() for d in densities for a in ([values["algo"]] if "algo" in values
                                                                             else algos)}


def whole_study(cells: dict[str, dict], out: str | os.PathLike, algos=("noisynet",)) -> dict[str, dict]:
    """The whole study's grid: every cell at low density (the screen's), and at every other density where the cell
    has a run folder in `out` (the finalists at high density, a probe there)."""
    return {name: values for name, values in grid(cells, tuple(DENSITIES), algos).items()
            if values["density"] == "low" or (Path(out) / name).is_dir()}


def seeds_on_disk(cells: dict[str, dict], out: str | os.PathLike) -> list[int]:
    """Every training seed with a run folder (`<out>/<cell>/seed<k>/`) of any of the cells, in order."""
    found = {int(p.name[4:]) for name in cells for p in (Path(out) / name).glob("seed*") if p.name[4:].isdigit()}
    return sorted(found)


def summarise(runs: list[Run]) -> list[dict]:
    """Per cell, over its finished seeds: median and 95% percentile-bootstrap CI of each metric, wall time."""
    import numpy as np
    from scipy.stats import bootstrap

    rows = []
    for cell in dict.fromkeys(r.cell for r in runs):
        finals = [final_eval(r) for r in runs if r.cell == cell and is_done(r)]
        config = next(r.config for r in runs if r.cell == cell)
        row = {"cell": cell, "seeds": len(finals), "episodes": config.episodes,
               "deviations": sum(k != "reward" for k in config.env_config) + len(config.env_config.get("reward", {}))}
        for metric in METRICS:
            values = np.array([f[metric] for f in finals], dtype=float)
            row[metric] = float(np.median(values)) if len(values) else float("nan")
            if len(values) > 1 and np.ptp(values) > 0:
                ci = bootstrap((values,), np.median, method="percentile", random_state=0).confidence_interval
                row[f"{metric}_ci"] = (float(ci.low), float(ci.high))
            else:
                row[f"{metric}_ci"] = (row[metric], row[metric])
        row["wall_s"] = float(np.median([f["train_wall_s"] for f in finals])) if finals else float("nan")
        rows.append(row)
    return rows


def format_summary(rows: list[dict]) -> str:
    """The summary as a markdown table: median [95% CI] per metric."""
    head = "| cell | seeds | " + " | ".join(LABELS.get(m, m) for m in METRICS) + " | wall s per run |"
    lines = [head, "|" + "---|" * (len(METRICS) + 3)]
    for r in rows:
        if not r["seeds"]:
            lines.append(f"| {r['cell']} | 0 | " + " | ".join("not run yet" for _ in METRICS) + " | |")
            continue
        cells = [f"{r[m]:.2f} [{r[m + '_ci'][0]:.2f}, {r[m + '_ci'][1]:.2f}]" if m != "mean_return"
                 else f"{r[m]:.0f} [{r[m + '_ci'][0]:.0f}, {r[m + '_ci'][1]:.0f}]" for m in METRICS]
        lines.append(f"| {r['cell']} | {r['seeds']} | " + " | ".join(cells) + f" | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def budget(runs: list[Run], budgets=(200, 400, 600), window: int = 40) -> list[dict]:
    """What a shorter training budget would have given, read off the periodic greedy evaluations (evals.csv, on
    `eval_seeds`, not the held-out seeds): per cell and budget B, the median over seeds of each run's mean over its
    evaluations at episodes B - window < e <= B. A budget beyond a run's episodes is skipped."""
    import csv

    import numpy as np

    logged = [m for m in METRICS if m in EVAL_FIELDS]  # evals.csv has no own-lane counts
    rows = []
    for cell in dict.fromkeys(r.cell for r in runs):
        done = [r for r in runs if r.cell == cell and is_done(r)]
        done = [r for r in done if (r.folder / "evals.csv").exists()]  # SB3's runs have no periodic evaluations
        for b in budgets:
            per_seed = []
            for run in done:
                with open(run.folder / "evals.csv", newline="") as f:
                    window_rows = [e for e in csv.DictReader(f) if b - window < int(e["episode"]) <= b]
                if window_rows and b <= run.config.episodes:
                    per_seed.append({m: np.mean([float(e[m]) for e in window_rows]) for m in logged})
            if per_seed:
                rows.append({"cell": cell, "budget": b, "seeds": len(per_seed)}
                            | {m: float(np.median([p[m] for p in per_seed])) for m in logged})
    return rows


def format_budget(rows: list[dict]) -> str:
    logged = [m for m in METRICS if m in EVAL_FIELDS]
    lines = ["| cell | episodes | seeds | " + " | ".join(LABELS.get(m, m) for m in logged) + " |",
             "|" + "---|" * (len(logged) + 3)]
    for r in rows:
        lines.append(f"| {r['cell']} | {r['budget']} | {r['seeds']} | " + " | ".join(
            f"{r[m]:.2f}" if m != "mean_return" else f"{r[m]:.0f}" for m in logged) + " |")
    return "\n".join(lines)


def references(cells: dict[str, dict], out: str | os.PathLike, seeds=HELD_OUT_SEEDS, workers: int | None = None,
               progress: bool = True) -> dict[str, dict]:
    """The reference platoons (REFERENCE_POLICIES: scripted, random, each constant action) in each cell's scene
    (density and env_config), on the same held-out seeds as the learners -> {cell: {policy: metrics}}. Cached in
    `<out>/references.json` with each cell's scene; a policy is evaluated once per scene, and again only when the
    cache lacks it (or a metric `evaluate` now reports)."""
    path = Path(out) / "references.json"
    before = path.read_text() if path.exists() else ""
    saved = _read_references(path)
    complete = lambda metrics: not _stale(metrics)  # noqa: E731
    known = {}  # (scene, policy) -> metrics already cached for any cell of that scene
    for entry in saved.values():
        for policy, metrics in entry.get("policies", {}).items():
            if complete(metrics) and "scene" in entry:
                known[json.dumps(entry["scene"], sort_keys=True), policy] = metrics
    jobs, todo = [], {}  # todo: (scene, policy) -> the cells waiting for it
    for name, values in cells.items():
        scene = json.loads(json.dumps({"density": values.get("density", TrainConfig.density),
                                       "env_config": values.get("env_config", DEFAULT_ENV_CONFIG),
                                       "seeds": [int(s) for s in seeds]}))
        key = json.dumps(scene, sort_keys=True)
        kept = saved.get(name, {}).get("policies", {}) if saved.get(name, {}).get("scene") == scene else {}
        # an entry being brought up to date keeps its old metrics until the new ones replace them (a crash loses none)
        saved[name] = {"scene": scene, "policies": kept | {p: known[key, p] for p in REFERENCE_POLICIES
                                                           if (key, p) in known}}
        for policy in (p for p in REFERENCE_POLICIES if (key, p) not in known):
            if (key, policy) not in todo:
                jobs.append(Job(policy, scene["density"], scene["env_config"], tuple(scene["seeds"])))
            todo.setdefault((key, policy), []).append(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    for ((_, policy), names), rows in zip(todo.items(), play_all(jobs, workers, progress)):
        for name in names:
            saved[name]["policies"][policy] = summarise_episodes(rows)
        write_json(path, saved)  # as each policy finishes: a crash keeps the finished ones
    if json.dumps(saved, indent=2) != before:
        write_json(path, saved)
    return {name: {p: saved[name]["policies"][p] for p in REFERENCE_POLICIES} for name in cells}


def _read_references(path: Path) -> dict:
    """references.json, checked: {cell: {"scene": {...}, "policies": {policy: metrics with a finite mean_return}}}
    ({} if there is none; an entry may lack either key); RunFileError naming the file otherwise."""
    import math

    if not path.exists():
        return {}
    saved = read_json(path)
    for name, entry in saved.items():
        policies = entry.get("policies", {}) if isinstance(entry, dict) else None
        ok = isinstance(entry, dict) and isinstance(entry.get("scene", {}), dict) and isinstance(policies, dict)
        ok = ok and all(isinstance(m, dict) and isinstance(m.get("mean_return"), (int, float))
                        and math.isfinite(m["mean_return"]) for m in policies.values())
        if not ok:
            raise RunFileError(f"{path}: the entry {name!r} is not a scene and its policies' metrics; delete the file "
                               "to have the references computed again")
    return saved


def read_references(out: str | os.PathLike) -> dict[str, dict]:
    """The cached reference platoons of a results folder, computing nothing -> {cell: {policy: metrics}} ({} if
    there is no cache yet)."""
    return {name: entry["policies"] for name, entry in _read_references(Path(out) / "references.json").items()
            if "policies" in entry}


def best_constant(policies: dict[str, dict]) -> str:
    """The constant platoon with the highest held-out return among a scene's reference policies."""
    return max((p for p in policies if p.startswith("constant:")), key=lambda p: policies[p]["mean_return"])


def format_references(refs: dict[str, dict]) -> str:
    """The reference policies' held-out metrics per cell, as a markdown table; the best constant platoon marked."""
    lines = ["| cell | policy | " + " | ".join(LABELS.get(m, m) for m in METRICS) + " |",
             "|" + "---|" * (len(METRICS) + 2)]
    for cell, policies in refs.items():
        best = best_constant(policies)
        for policy, m in policies.items():
            lines.append(f"| {cell} | {policy}{' (best constant)' if policy == best else ''} | " + " | ".join(
                f"{m[k]:.2f}" if k != "mean_return" else f"{m[k]:.0f}" for k in METRICS) + " |")
    return "\n".join(lines)


# ----- has it learned? ----------------------------------------------------------------------------------------
def t_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of per-seed values (the training seed is the unit of replication) and its Student-t interval:
        mean ± t_{n-1, (1+level)/2} s / √n,   s the sample standard deviation over the n seeds
    (nan bounds with one seed). At n = 5 a 95% percentile bootstrap of the mean covers about 0.84-0.88 of the
    time; this interval covers 0.95 for normal data (tests/test_study.py simulates both)."""
    import numpy as np
    from scipy.stats import t

    d = np.asarray(values, dtype=float)
    mean = float(d.mean())
    if len(d) < 2:
        return mean, float("nan"), float("nan")
    half = float(t.ppf((1 + level) / 2, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)))
    return mean, mean - half, mean + half


def format_interval(interval: tuple[float, float, float], digits: int = 1) -> str:
    """(mean, low, high) -> "+6.0 [+1.0, +11.0]"; one seed has no interval: "+6.0 [1 seed: no interval]"."""
    mean, low, high = interval
    if math.isnan(low):
        return f"{mean:+.{digits}f} [1 seed: no interval]"
    return f"{mean:+.{digits}f} [{low:+.{digits}f}, {high:+.{digits}f}]"


def welch_interval(x, y, level: float = 0.95) -> tuple[float, float, float]:
    """mean(x) - mean(y) of two independent groups of per-seed values, with Welch's t interval (unequal variances,
    Welch-Satterthwaite degrees of freedom; nan bounds with fewer than 2 seeds in a group)."""
    import numpy as np
    from scipy.stats import t

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    diff = float(x.mean() - y.mean())
    if min(len(x), len(y)) < 2:
        return diff, float("nan"), float("nan")
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    if vx + vy == 0:
        return diff, diff, diff
    dof = (vx + vy) ** 2 / (vx ** 2 / (len(x) - 1) + vy ** 2 / (len(y) - 1))
    half = float(t.ppf((1 + level) / 2, dof) * np.sqrt(vx + vy))
    return diff, diff - half, diff + half


def scene_paired(learner: dict, reference: dict) -> float:
    """One seed's d_k: the mean over scenes of (learner - reference) return, scene by scene. Both are evaluation
    dicts (`evaluate`'s) on the same env seeds; with per-episode "returns" they are paired episode by episode, else
    (files written before those were kept) by their means. Different scenes raise ValueError."""
    import numpy as np

    seeds = [e.get("seeds", e.get("eval_seeds")) for e in (learner, reference)]
    if None not in seeds and list(seeds[0]) != list(seeds[1]):
        raise ValueError(f"cannot pair evaluations on different scenes ({seeds[0][:3]}... and {seeds[1][:3]}...)")
    if "returns" in learner and "returns" in reference:
        return float(np.mean(np.subtract(learner["returns"], reference["returns"])))
    return float(learner["mean_return"] - reference["mean_return"])


def learned_test(learner: list[dict], constant: dict, untrained: list[dict],
                 pretrained: list[dict] | None = None) -> dict:
    """The learned test. `learner`, `untrained`, `pretrained`: held-out evaluations per training seed, in seed order
    (the trained network, the one it started from, the one DQfD pre-training gave; None without demonstrations);
    `constant`: the best constant platoon's, on the same scenes. The start is the better (higher mean return) of
    untrained and pretrained. Per seed k, scene-paired (`scene_paired`):
        d_k = R_k(trained) - R(constant),   d'_k = R_k(trained) - R_k(start),
    learned iff the Student-t 95% interval over seeds (`t_interval`) of mean(d) and of mean(d') both lie above 0."""
    import numpy as np

    starts = {"untrained": untrained, **({"pre-trained": pretrained} if pretrained else {})}
    for name, evals in starts.items():
        if len(evals) != len(learner):
            raise ValueError(f"need one {name} evaluation per learner seed, got {len(evals)} for {len(learner)}")
    mean = lambda evals: float(np.mean([e["mean_return"] for e in evals]))  # noqa: E731
    start = max(starts, key=lambda name: mean(starts[name]))
    vs = {name: t_interval([scene_paired(a, b) for a, b in zip(learner, evals)]) for name, evals in starts.items()}
    vs_constant = t_interval([scene_paired(e, constant) for e in learner])
    return {"seeds": len(learner), "learner": mean(learner), "constant": float(constant["mean_return"]),
            "untrained": mean(untrained), "pretrained": mean(pretrained) if pretrained else None, "start": start,
            "vs_constant": vs_constant, "vs_untrained": vs["untrained"], "vs_pretrained": vs.get("pre-trained"),
            "vs_start": vs[start], "learned": bool(vs_constant[1] > 0 and vs[start][1] > 0)}


def what_it_did(test: dict, teacher: float) -> str:
    """"learned" (the learned test passed); "imitated": it has demonstrations, its return is below its teacher's
    (`teacher`, the scripted platoon's return on the same scenes) and not above its own pre-trained network (the
    interval of learner - pre-trained reaches 0); else "not learned". One seed has no interval: "undecided"."""
    if test["seeds"] < 2:
        return "undecided (1 seed)"
    if test["learned"]:
        return "learned"
    if test["vs_pretrained"] is not None and test["learner"] < teacher and not test["vs_pretrained"][1] > 0:
        return "imitated"
    return "not learned"


def learned_row(group: list[Run], policies: dict[str, dict]) -> dict:
    """The learned test of one group of finished runs (one cell, its seeds) against its scene's references, and
    what the runs did (`what_it_did`, the scripted platoon the teacher)."""
    best = best_constant(policies)
    pretrained = [pretrained_eval(r) for r in group]
    test = learned_test([final_eval(r) for r in group], policies[best], [untrained_eval(r) for r in group],
                        pretrained if all(pretrained) and pretrained else None)
    return test | {"best_constant": best, "did": what_it_did(test, policies["scripted"]["mean_return"])}


def format_learned(rows: dict[str, dict]) -> str:
    """{name: learned_row} -> a markdown table: the returns, the scene-paired differences with their Student-t 95%
    intervals over seeds, the verdict and what the runs did."""
    lines = ["| cell | seeds | learner return | best constant platoon (return) | untrained networks | after "
             "pre-training | learner - best constant [95% t] | learner - its start [95% t] | learned? | did |",
             "|" + "---|" * 10]
    for name, r in rows.items():
        pre = "n/a" if r["pretrained"] is None else f"{r['pretrained']:.1f}"
        lines.append(f"| {name} | {r['seeds']} | {r['learner']:.1f} | {r['best_constant']} ({r['constant']:.1f}) | "
                     f"{r['untrained']:.1f} | {pre} | {format_interval(r['vs_constant'])} | "
                     f"{format_interval(r['vs_start'])} ({r['start']}) | "
                     f"{'yes' if r['learned'] else 'no'} | {r.get('did', '')} |")
    return "\n".join(lines)


# The target for the default setting (the first screen's), and the rule that picks it, stated before the study's
# results: the cheapest cell (fewest training episodes, then fewest departures from the paper's scene) whose medians
# over seeds meet every target; if none does, the cell that meets the most targets, then the smallest total shortfall (a
# tie there, an addition once the screening showed one: the cheaper cell, as above).
TARGET = {"collision_rate": ("<=", 0.10), "overtake_rate": (">=", 0.6), "cohesion": (">=", 0.5)}


def shortfalls(row: dict, target: dict = TARGET) -> dict[str, float]:
    """How far each median misses its target (0 where it is met)."""
    return {k: max(0.0, (row[k] - bound) if op == "<=" else (bound - row[k])) for k, (op, bound) in target.items()}


def choose(rows: list[dict], target: dict = TARGET) -> tuple[dict, bool]:
    """The chosen cell's summary row by the rule above, and whether it meets the target."""
    if not rows:
        raise ValueError("no finished cells to choose from")
    met = [r for r in rows if not any(shortfalls(r, target).values())]
    if met:
        return min(met, key=lambda r: (r["episodes"], r["deviations"])), True
    best = min(rows, key=lambda r: (sum(v > 0 for v in shortfalls(r, target).values()),
                                    round(sum(shortfalls(r, target).values()), 9), r["episodes"], r["deviations"]))
    return best, False


# ----- the learner target, and the frontier of the cells that miss it ---------------------------------
@dataclass(frozen=True)
class LearnerTarget:
    """The learner target, stated before the second screen: medians over training seeds of the held-out
    evaluation, at low and high density."""

    over_best_constant: float = 30.0
    """return - the best constant platoon's return, at least, with the Student-t 95% interval of the mean above 0"""
    collision_rate: float = 0.05
    """at most, judged with the safety layers off (the evaluation's unshielded twin, where it has one)"""
    own_lane_overtake_rate: tuple[tuple[str, float], ...] = (("low", 0.5), ("high", 0.3))
    """at least, per density; the target sets none at middle density"""
    cohesion: float = 0.5
    """at least"""
    of_scripted: float = 0.85
    """return / the scripted platoon's return, at least (and the return above the two-phase plan's)"""
    train_wall_s: float = 900.0
    """the slowest run's training time in seconds, at most (15 min on one core)"""


CLAUSES = ("return - best constant", "collision rate", "own-lane overtake rate", "cohesion", "return / scripted",
           "return - two-phase plan", "slowest run s")


def target_check(evals: list[dict], policies: dict[str, dict], density: str,
                 target: LearnerTarget = LearnerTarget()) -> dict[str, tuple[float, bool | None]]:
    """The learner target for one cell: its runs' held-out evaluations (final_eval.json, one per training seed)
    against its scene's reference platoons -> {clause: (value, met)}, in the order of CLAUSES; met is None where
    the target sets no bound (the own-lane overtake rate at middle density)."""
    import numpy as np

    median = lambda key: float(np.median([e[key] for e in evals]))  # noqa: E731
    returns = np.array([e["mean_return"] for e in evals], dtype=float)
    ret, constant = float(np.median(returns)), policies[best_constant(policies)]["mean_return"]
    ci_low = t_interval(returns - constant)[1]  # nan with one seed: not met
    lane = dict(target.own_lane_overtake_rate).get(density)
    # judged without the safety layers where the evaluation has its unshielded twin (`complete(shields=True)`)
    collisions = float(np.median([e.get("unshielded", e)["collision_rate"] for e in evals]))
    wall = max(e["train_wall_s"] for e in evals)
    return {"return - best constant": (ret - constant, ret - constant >= target.over_best_constant and ci_low > 0),
            "collision rate": (collisions, collisions <= target.collision_rate),
            "own-lane overtake rate": (median("own_lane_overtake_rate"),
                                       None if lane is None else median("own_lane_overtake_rate") >= lane),
            "cohesion": (median("cohesion"), median("cohesion") >= target.cohesion),
            "return / scripted": (ret / policies["scripted"]["mean_return"],
                                  ret >= target.of_scripted * policies["scripted"]["mean_return"]),
            "return - two-phase plan": (ret - policies["two-phase"]["mean_return"],
                                        ret > policies["two-phase"]["mean_return"]),
            "slowest run s": (wall, wall <= target.train_wall_s)}


def format_target_check(checks: dict[str, dict], target: LearnerTarget = LearnerTarget()) -> str:
    """{name: (seeds, target_check)} -> a markdown table, one row per name, each clause's value and yes/no."""
    lanes = ", ".join(f"{b} {d}" for d, b in target.own_lane_overtake_rate)
    bounds = (f">= +{target.over_best_constant:.0f}, CI > 0", f"<= {target.collision_rate}", f">= {lanes}",
              f">= {target.cohesion}", f">= {target.of_scripted}", "> 0", f"<= {target.train_wall_s:.0f}")
    lines = ["| cell | seeds | " + " | ".join(f"{c} ({b})" for c, b in zip(CLAUSES, bounds)) + " | clauses met |",
             "|" + "---|" * (len(CLAUSES) + 3)]
    formats = ("{:+.1f}", "{:.2f}", "{:.2f}", "{:.2f}", "{:.2f}", "{:+.1f}", "{:.0f}")
    for name, (seeds, check) in checks.items():
        cells = [fmt.format(check[c][0]) + ("" if check[c][1] is None else " yes" if check[c][1] else " no")
                 for c, fmt in zip(CLAUSES, formats)]
        met = [v[1] for v in check.values() if v[1] is not None]
        lines.append(f"| {name} | {seeds} | " + " | ".join(cells) + f" | {sum(met)} of {len(met)} |")
    return "\n".join(lines)


def frontier(runs: list[Run], refs: dict[str, dict]) -> dict[str, tuple[int, dict]]:
    """The learner target for every finished cell with reference platoons -> {cell: (seeds, target_check)}, the
    cells that meet the most clauses first, then by return over the best constant platoon."""
    checks = {}
    for cell in dict.fromkeys(r.cell for r in runs):
        group = [r for r in runs if r.cell == cell and is_done(r)]
        if group and cell in refs:
            checks[cell] = (len(group), target_check([final_eval(r) for r in group], refs[cell],
                                                     group[0].config.density))
    met = lambda check: sum(bool(v[1]) for v in check.values())  # noqa: E731
    return dict(sorted(checks.items(), key=lambda kv: (-met(kv[1][1]), -kv[1][1]["return - best constant"][0])))


def pareto(checks: dict[str, tuple[int, dict]]) -> list[str]:
    """The cells no other cell beats on both cohesion and return - best constant (at least as good on both, better
    on one), by cohesion."""
    point = {c: (check["cohesion"][0], check["return - best constant"][0]) for c, (_, check) in checks.items()}
    beaten = lambda a, b: b[0] >= a[0] and b[1] >= a[1] and b != a  # noqa: E731
    return sorted((c for c in point if not any(beaten(point[c], point[o]) for o in point)), key=lambda c: point[c])


def plot_frontier(checks: dict[str, tuple[int, dict]], path: str | os.PathLike, title: str = "",
                  references: dict[str, dict] | None = None, target: LearnerTarget = LearnerTarget()) -> None:
    """The frontier as a scatter: per cell, cohesion against return - the best constant platoon's, coloured by
    the clauses of the target it meets, the Pareto front joined and named; the target's corner shaded; with
    `references` (a scene's reference platoons), the scripted platoon and the two-phase plan marked."""
    import matplotlib.pyplot as plt

    point = {c: (check["cohesion"][0], check["return - best constant"][0]) for c, (_, check) in checks.items()}
    marks = {}
    if references:
        constant = references[best_constant(references)]["mean_return"]
        marks = {p: (references[p]["cohesion"], references[p]["mean_return"] - constant)
                 for p in ("scripted", "two-phase")}
    ys = [y for _, y in [*point.values(), *marks.values()]] or [0.0]
    top = max(max(ys), target.over_best_constant) + 10
    fig, ax = plt.subplots(figsize=(9, 6))
    ax.fill_between([target.cohesion, 1.05], target.over_best_constant, top, color="tab:green", alpha=0.12,
                    label="the target's cohesion and return clauses")
    ax.axhline(0, color="grey", lw=0.8)
    met = [sum(bool(v[1]) for v in check.values()) for _, check in checks.values()]
    dots = ax.scatter([x for x, _ in point.values()], [y for _, y in point.values()], c=met, cmap="viridis", vmin=0,
                      vmax=len(CLAUSES), s=40, zorder=3)
    front = pareto(checks)
    ax.plot([point[c][0] for c in front], [point[c][1] for c in front], "--", color="tab:red", lw=1,
            label="Pareto front of the cells")
    for c in front:
        ax.annotate(c.split("-default+", 1)[-1], point[c], fontsize=7, xytext=(4, 3), textcoords="offset points")
    for (name, (x, y)), marker in zip(marks.items(), ("x", "^")):
        ax.scatter(x, y, marker=marker, color="tab:blue", s=60, zorder=4,
                   label={"scripted": "the scripted platoon", "two-phase": "the two-phase plan"}[name])
    fig.colorbar(dots, ax=ax, label="clauses of the target met")
    ax.set(xlim=(-0.05, 1.05), ylim=(min(ys) - 10, top), xlabel="cohesion (median over seeds)",
           ylabel="return - the best constant platoon's (median over seeds)", title=title)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----- the exploration screen: σ0 for NoisyNet-MADQN, the ε schedule for MADQN, tuned equally ------------------
# Three values per algorithm, in the paper-literal and the default setting, at low and high density, training seeds
# 0-4, held-out scenes HELD_OUT_SEEDS. The current value's runs are the earlier comparisons' seeds 0-4 (the records:
# results/compare-default-before-screen, results/compare-paper-before-screen), so they are not trained again. A
# screen only chooses: its runs are never reported as results.
SCREEN_SETTINGS = {  # setting -> (the preset of its values before the screen, the comparison that ran them)
    "default": ("default-before-screen", "results/compare-default-before-screen"),
    "paper": ("paper-before-screen", "results/compare-paper-before-screen"),
}
SCREEN_DENSITIES = ("low", "high")
EXPLORATION = {  # algo -> {value name: TrainConfig fields}, from less exploration to more
    "noisynet": {"sigma0-0.1": {"sigma0": 0.1}, "sigma0-0.25": {"sigma0": 0.25}, "sigma0-0.5": {"sigma0": 0.5}},
    "madqn": {"eps-0.01-100": {"eps_end": 0.01, "eps_decay_episodes": 100},
              "eps-0.05-100": {"eps_end": 0.05, "eps_decay_episodes": 100},
              "eps-0.1-100": {"eps_end": 0.1, "eps_decay_episodes": 100}},
}
CURRENT = {"noisynet": "sigma0-0.5", "madqn": "eps-0.05-100"}  # the values before the screen (runs.BEFORE_SCREEN)
# If a choice is at an edge of its grid, both algorithms' grids of that setting grow one step past that side.
EXTENSION = {"less": {"noisynet": ("sigma0-0.05", {"sigma0": 0.05}),
                      "madqn": ("eps-0.005-100", {"eps_end": 0.005, "eps_decay_episodes": 100})},
             "more": {"noisynet": ("sigma0-1", {"sigma0": 1.0}),
                      "madqn": ("eps-0.2-100", {"eps_end": 0.2, "eps_decay_episodes": 100})}}


def exploration_cells(values: dict[str, dict[str, dict]] = EXPLORATION) -> dict[str, dict]:
    """The screen's cells to train, `<setting>/<density>/<algo>/<value>`, without the current values (their runs
    are the comparisons')."""
    return {f"{s}/{d}/{a}/{name}": merge(PRESETS[preset], {"density": d, "algo": a, **fields})
            for s, (preset, _) in SCREEN_SETTINGS.items() for d in SCREEN_DENSITIES for a, grid_ in values.items()
            for name, fields in grid_.items() if name != CURRENT[a]}


def screen_folder(setting: str, density: str, algo: str, value: str, out: str | os.PathLike) -> Path:
    """Where one screen value's seeds live: its comparison's folder for the current value, else `out`'s."""
    if value == CURRENT[algo]:
        return Path(SCREEN_SETTINGS[setting][1]) / density / algo
    return Path(out) / setting / density / algo / value


def screen_differences(out: str | os.PathLike = "results/exploration", seeds=range(5),
                       values: dict[str, dict[str, dict]] = EXPLORATION) -> dict[tuple[str, str, str, str], dict]:
    """Per (setting, density, algo, value): {seed: the mean over scenes of (learner - the best constant platoon of
    the scene)} for the seeds whose final_eval.json is on disk (a mean of differences on the same scenes is the
    difference of the means)."""
    diffs = {}
    for setting, (_, compare_out) in SCREEN_SETTINGS.items():
        refs = read_references(compare_out)
        for density in SCREEN_DENSITIES:
            if density not in refs:
                continue
            constant = refs[density][best_constant(refs[density])]["mean_return"]
            for algo, grid_ in values.items():
                for value in grid_:
                    folder = screen_folder(setting, density, algo, value, out)
                    files = {k: folder / f"seed{k}" / "final_eval.json" for k in seeds}
                    diffs[setting, density, algo, value] = {k: read_eval(f)["mean_return"] - constant
                                                            for k, f in files.items() if f.exists()}
    return diffs


def choose_exploration(out: str | os.PathLike = "results/exploration", seeds=range(5),
                       values: dict[str, dict[str, dict]] = EXPLORATION) -> dict[tuple[str, str], dict]:
    """The screen's choice rule, stated before its runs. For each (setting, algo): the value with the highest mean,
    over low and high density, of the per-seed mean over scenes of (learner - the best constant platoon of the
    scene); a tie goes to the current value. -> {(setting, algo): {"scores": {value: score or None if a seed is
    missing}, "chosen": value or None (not every score known), "edge": "less" | "more" | None}}; "edge" says the
    chosen value is at that end of the grid, so both algorithms' grids of the setting grow one step (EXTENSION)."""
    import numpy as np

    diffs, seeds = screen_differences(out, seeds, values), list(seeds)
    choice = {}
    for setting in SCREEN_SETTINGS:
        for algo, grid_ in values.items():
            scores = {}
            for value in grid_:
                per_seed = [diffs.get((setting, d, algo, value), {}) for d in SCREEN_DENSITIES]
                complete_ = all(sorted(p) == sorted(seeds) for p in per_seed)
                scores[value] = float(np.mean([np.mean(list(p.values())) for p in per_seed])) if complete_ else None
            chosen = edge = None
            if all(s is not None for s in scores.values()):
                best = max(scores.values())
                tied = [v for v, s in scores.items() if s == best]
                chosen = CURRENT[algo] if CURRENT[algo] in tied else tied[0]
                order = list(grid_)
                edge = "less" if chosen == order[0] else "more" if chosen == order[-1] else None
            choice[setting, algo] = {"scores": scores, "chosen": chosen, "edge": edge}
    return choice


def extended_exploration(choice: dict[tuple[str, str], dict], values=EXPLORATION) -> dict[str, dict]:
    """The grids of every setting where a choice fell on an edge, grown by EXTENSION on that side for both
    algorithms -> {setting: {algo: {value: fields}}} (settings with no edge choice are left out)."""
    grown = {}
    for (setting, _), c in choice.items():
        if c["edge"]:
            grids = grown.setdefault(setting, {a: dict(v) for a, v in values.items()})
            for algo, (name, fields) in EXTENSION[c["edge"]].items():
                grids[algo] = ({name: fields, **grids[algo]} if c["edge"] == "less" else {**grids[algo], name: fields})
    return grown


def screen(out: str | os.PathLike = "results/exploration", seeds=range(5)) -> tuple[dict, dict, dict]:
    """The whole screen as the rule reads it: the first choice on EXPLORATION, then, in every setting where it fell
    on an edge, the choice again on that setting's grown grids. -> (choice, per-seed differences as
    screen_differences gives them, each setting's values in its grid's order, from less exploration to more; the
    cells still to train: the grown grids' new values); a choice made again on grown grids keeps the first one as
    "first_grid" ({"chosen", "edge"})."""
    choice = choose_exploration(out, seeds)
    first_grid = {k: {"chosen": c["chosen"], "edge": c["edge"]} for k, c in choice.items()}
    grown = extended_exploration(choice)
    diffs = {k: d for s in SCREEN_SETTINGS for k, d in screen_differences(out, seeds, grown.get(s, EXPLORATION)).items()
             if k[0] == s}
    to_train = {}
    for setting, grids in grown.items():
        choice.update({k: c | {"first_grid": first_grid[k]} for k, c in choose_exploration(out, seeds, grids).items()
                       if k[0] == setting})
        first = {f"/{v}" for grid_ in EXPLORATION.values() for v in grid_}
        to_train.update({name: cell for name, cell in exploration_cells(grids).items()
                         if name.startswith(f"{setting}/") and not name.endswith(tuple(first))})
    return choice, diffs, to_train


EXPLORATION_AXES = {"noisynet": ("NoisyNet-MADQN", "σ0", "sigma0"),  # algo -> its name, axis label, field
                    "madqn": ("MADQN", "ε floor (decay over 100 episodes)", "eps_end")}


def plot_exploration(choice: dict[tuple[str, str], dict], diffs: dict[tuple[str, str, str, str], dict],
                     path: str | os.PathLike) -> None:
    """The screen as a figure: a row per setting, a panel per (algo, density); in each, per value of the
    exploration parameter, every training seed's mean over scenes of (learner - the best constant platoon) as a
    dot and their mean with its Student-t 95% interval; the value the rule chose in bold."""
    import matplotlib.pyplot as plt
    import numpy as np

    panels = [(a, d) for a in EXPLORATION for d in SCREEN_DENSITIES]
    settings = list(SCREEN_SETTINGS)
    fig, axes = plt.subplots(len(settings), len(panels), figsize=(3.6 * len(panels), 3.4 * len(settings)),
                             squeeze=False)
    for row, setting in zip(axes, settings):
        for ax, (algo, density) in zip(row, panels):
            values = [v for (s, d, a, v) in diffs if (s, d, a) == (setting, density, algo)]
            cells = {v: diffs[setting, density, algo, v] for v in values}
            name, label, field = EXPLORATION_AXES[algo]
            grids = {**EXPLORATION[algo], **{n: f for side in EXTENSION.values() for a, (n, f) in side.items()
                                             if a == algo}}
            ticks = [f"{grids[v][field]:g}" for v in values]
            for x, v in enumerate(values):
                per_seed = list(cells[v].values())
                ax.scatter(x + np.linspace(-0.12, 0.12, len(per_seed)), per_seed, s=14, color="tab:blue", alpha=0.7)
                if len(per_seed) >= 2:
                    mean, lo, hi = t_interval(per_seed)
                    ax.errorbar(x + 0.25, mean, yerr=[[mean - lo], [hi - mean]], fmt="o", color="black", capsize=3)
            ax.axhline(0, color="grey", lw=0.8)
            ax.set_xticks(range(len(values)), ticks)
            for tick, v in zip(ax.get_xticklabels(), values):
                if v == choice.get((setting, algo), {}).get("chosen"):
                    tick.set_fontweight("bold")
            ax.set(xlim=(-0.5, len(values) - 0.3), xlabel=label,
                   title=f"{setting} / {density} / {name}")
        row[0].set_ylabel("learner - best constant platoon")
    fig.suptitle("The exploration screen (training seeds as dots; mean and Student-t 95% interval in black; "
                 "the rule's choice in bold); it only chooses", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_exploration(choice: dict[tuple[str, str], dict]) -> str:
    """The screen's scores as a markdown table: one row per (setting, algo), the chosen value marked, and, where the
    grids grew, the first grid's choice that grew them."""
    lines = ["| setting | algo | value: mean over low, high of (learner - best constant) | chosen | at an edge "
             "| the first grid's choice |", "|---|---|---|---|---|---|"]
    for (setting, algo), c in choice.items():
        scores = ", ".join(f"{v} {'not run yet' if s is None else f'{s:+.1f}'}" for v, s in c["scores"].items())
        first = c.get("first_grid")
        if first is None:  # a choice on the first grid: it grows the grids if it is at an edge
            grew = (f"{c['chosen']}, at the {c['edge']} edge: the grids grow" if c["edge"] else
                    f"{c['chosen']}: the grids do not grow" if c["chosen"] else "not yet")
        else:
            grew = (f"{first['chosen']}, at the {first['edge']} edge: the grids grew" if first["edge"] else
                    f"{first['chosen']}: the other algorithm's grew them" if first["chosen"] else
                    "not yet: the other algorithm's grew them")
        lines.append(f"| {setting} | {algo} | {scores} | {c['chosen'] or 'not yet'} | {c['edge'] or 'no'} | {grew} |")
    return "\n".join(lines)


def format_screen(choice: dict[tuple[str, str], dict], diffs: dict[tuple[str, str, str, str], dict]) -> str:
    """The screen's summary in markdown: the rule, its choice per (setting, algo), and every cell's per-seed
    (learner - best constant) with its mean and Student-t 95% interval over the seeds."""
    lines = ["# The exploration screen (it only chooses; its runs are never reported as results)", "",
             "Rule (`study.choose_exploration`, committed before the runs): for each setting and algorithm, the value "
             "with the highest mean, over low and high density, of the per-seed mean over the scenes of (learner - "
             "the best constant platoon of the scene); a tie goes to the current value. A choice at the edge of its "
             "grid grows both algorithms' grids of that setting one step on that side (`study.EXTENSION`).", "",
             format_exploration(choice), "",
             "| setting | density | algo | value | seeds | per seed: learner - best constant | mean [t 95%] |",
             "|---|---|---|---|---|---|---|"]
    for (setting, density, algo, value), per_seed in diffs.items():
        values = list(per_seed.values())
        ci = format_interval(t_interval(values)) if values else "n/a"
        shown = ", ".join(f"{k}: {v:+.1f}" for k, v in per_seed.items()) or "not run yet"
        lines.append(f"| {setting} | {density} | {algo} | {value} | {len(values)} | {shown} | {ci} |")
    return "\n".join(lines)
