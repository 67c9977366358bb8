"""Step 6, the sweep runner: a grid of training settings x seeds -> resumable runs on disk, in parallel.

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
of other settings is a one-line error and nothing is written. `complete` brings finished runs' evaluation files up
to date when `evaluate` reports more than it did when they ran.

Backends: `process` (default) runs one worker process per core on this machine; `ray` sends each run as a task to
a Ray cluster (`address=None` starts a local one): each task trains in a scratch folder of its node and returns the
run's small files, which this driver writes into its own `<out>`. Ray is optional (`requirements-ray.txt`).
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from platoon.env import make_env
from platoon.evaluation import (EPISODE_FIELDS, EVAL_METRICS, HELD_OUT_SEEDS, evaluate, greedy_policy, play,
                                reference_policy, summarise_episodes)
from platoon.madqn import TrainConfig, load_network, train, untrained_network
from platoon.planner import PlannerBudget, planner_policy
from platoon.runs import RunLock, read_json, write_atomically, write_json
from platoon.scenes import unshielded
from platoon.settings import REMOVED, merge, removed_variants, with_defaults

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
    demo_cache: Path | None = None
    """where its demonstrations are cached, shared by the sweep's runs (`dqfd.cached_episodes`; None: not cached)"""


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
            run = Run(name, seed, config, out / name / f"seed{seed}", learner, retired, scenes, out / "demonstrations")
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
    on `run.scenes`, each also unshielded (both safety layers off, key "unshielded") where the scene has a layer on,
    write its files (the only writer of its folder: `RunLock`); -> its final_eval dict."""
    with RunLock(run.folder):
        return _train_and_evaluate(run)


def _train_and_evaluate(run: Run) -> dict:
    torch.set_num_threads(run.config.torch_threads)
    start = time.perf_counter()
    result = train(run.config, run.folder, progress=False, demo_cache=run.demo_cache)
    twin = unshielded(run.config.env_config)

    def held_out(q_net) -> dict:  # the run's scenes, and (where a layer is on) the same with both layers off
        policy, density = greedy_policy(q_net), run.config.density
        metrics = evaluate(policy, density, run.scenes, run.config.env_config) | {"eval_seeds": list(run.scenes)}
        return metrics if twin is None else metrics | {"unshielded": evaluate(policy, density, run.scenes, twin)}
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
    """One greedy evaluation: `policy` (a REFERENCE_POLICIES name, "untrained" with a run's `config`, "network"
    with a network.pt `path`, or "planner" with a `PlannerBudget`'s fields as `config`) in a scene, on env seeds."""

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
    elif job.policy == "planner":  # the ceiling, its budget in `config`
        policy = planner_policy(PlannerBudget(**job.config))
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


def stale(metrics: dict | None) -> bool:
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
            if stale(saved):
                jobs.append(job)
                todo.append((run, name, None))
            twin = unshielded(run.config.env_config)
            if shields and twin is not None and stale((saved or {}).get("unshielded")):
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
    train_run(scratch)
    return {name: (scratch.folder / name).read_bytes() for name in (*RUN_FILES, "sb3_model.zip")
            if (scratch.folder / name).exists()}


def train_run(run: Run) -> dict:
    """Train and evaluate one run with its learner: `run_one`, or `sb3_learner.run_sb3` for the SB3 learner."""
    if run.learner == "sb3-dqn":
        from platoon.sb3_learner import run_sb3

        return run_sb3(run)
    return run_one(run)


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
                for future in as_completed([pool.submit(train_run, r) for r in todo]):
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
