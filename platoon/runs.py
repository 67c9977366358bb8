"""Step 5, its bookkeeping: a run's folder, its CSV logs, its checkpoints, and one writer at a time.

Nothing here is Alg. 1; `platoon.madqn.train` calls it so that a run survives a crash or Ctrl-C. A run folder holds

    config.json    the run's TrainConfig
    episodes.csv   one row per training episode (`episode_fields`), appended and flushed as it ends
    evals.csv      the periodic greedy evaluations (`EVAL_FIELDS`; the paper's Fig. 4)
    checkpoint.pt  everything needed to go on exactly where the run stopped, every `checkpoint_every` episodes

One process writes a run folder at a time (`RunLock`, `writer.lock`). Resuming rewrites the CSVs from the
checkpoint's own logs, so a resumed run logs what an uninterrupted one would, whatever a kill left in them.
Every file is checked before it is used: a bad one is a `RunFileError`, one line naming the file, what is wrong
and what to do. Checkpoints are read with ``torch.load(..., weights_only=True)``: a file from elsewhere can hold
tensors, numbers, strings and containers of them, never code. numpy arrays are stored as tensors (`save_checkpoint`);
checkpoints written before that hold numpy arrays, and exactly the numpy types they need are allowed.
"""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from platoon.settings import removed_variants


def episode_fields(n_agents: int) -> list[str]:
    """Columns of episodes.csv; r_av<i> is agent i's mean local reward per step; action_gap and q_noise are the
    median action gap and the mean noise spread of `platoon.evaluation.q_diagnostics` over the episode's
    agent-steps (in the learner's reward_scale units)."""
    return ["episode", "return", *(f"r_av{i}" for i in range(n_agents)), "crashed", "overtakes", "mean_speed",
            "cohesion", "steps", "mean_loss", "exploration", "action_gap", "q_noise", "wall_s"]


EVAL_FIELDS = ["episode", "step", "mean_return", "collision_rate", "overtake_rate", "mean_overtakes", "cohesion",
               "mean_speed"]


def write_json(path: Path, data: dict) -> None:
    """Write atomically: a crash mid-write leaves the previous file (or none)."""
    Path(path).with_suffix(".tmp").write_text(json.dumps(data, indent=2))
    os.replace(Path(path).with_suffix(".tmp"), path)


def write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    """The header and `rows`, atomically: a kill mid-write leaves the previous file."""
    tmp = Path(path).with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def append_row(path: Path, fields: list[str], row: dict) -> None:
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fields).writerow(row)
        f.flush()


# ----- reading a run's files -----------------------------------------------------------------------------------
class RunFileError(RuntimeError):
    """A file a command reads that is missing, damaged or not what it should be; its message is one line."""


class CheckpointError(RunFileError):
    """A checkpoint that cannot be read, or that belongs to another run."""


def read_json(path: str | os.PathLike, numbers: tuple[str, ...] = (), lists: tuple[str, ...] = ()) -> dict:
    """A JSON object from `path` whose `numbers` keys are finite numbers and whose `lists` keys are lists of
    finite numbers (an evaluation's "returns", "seeds"); RunFileError, naming the file, otherwise."""
    path = Path(path)
    fix = "delete it to have it made again, or restore it (git checkout)"
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise RunFileError(f"{path} cannot be read as JSON ({str(err).splitlines()[0][:100]}); {fix}") from None
    if not isinstance(data, dict):
        raise RunFileError(f"{path} should hold a JSON object, holds a {type(data).__name__}; {fix}")
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)  # noqa: E731
    bad = [k for k in numbers if not number(data.get(k))]
    bad += [k for k in lists if k in data and not (isinstance(data[k], list) and all(map(number, data[k])))]
    if bad:
        raise RunFileError(f"{path}: {bad[0]!r} is missing or not a finite number{' list' if bad[0] in lists else ''}"
                           f"; {fix}")
    return data


# ----- one writer per run folder --------------------------------------------------------------------------------
class RunLocked(RunFileError):
    """Another process is writing the run folder."""


class RunLock:
    """``with RunLock(folder):`` one writer per run folder. An exclusive flock on ``<folder>/writer.lock``, which
    holds the writer's PID; the kernel drops it when the writer dies, however it dies, so a lock left by a killed
    writer is stale and the next writer takes it. A second writer gets RunLocked. Re-entrant within one process
    (`study.run_one` holds it around `madqn.train`, which takes it too). POSIX only; elsewhere it does nothing."""

    _held: dict[str, list] = {}  # this process's locks: resolved folder -> [file descriptor, depth]

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.path = self.folder / "writer.lock"

    def __enter__(self) -> "RunLock":
        key = str(self.folder.resolve())
        if key in self._held:
            self._held[key][1] += 1
            return self
        try:
            import fcntl
        except ImportError:  # not POSIX
            return self
        self.created = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:  # a lock file unlinked by its last holder between our open and flock is not the lock: again
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = os.read(fd, 32).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise RunLocked(f"{self.folder} is being written by another process (PID {pid}); wait for it to "
                                "finish or stop it, then run the command again (it resumes)") from None
            if self.path.exists() and os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._held[key] = [fd, 1]
        return self

    def __exit__(self, *exc) -> None:
        key = str(self.folder.resolve())
        if key not in self._held:
            return
        self._held[key][1] -= 1
        if self._held[key][1]:
            return
        fd, _ = self._held.pop(key)
        self.path.unlink(missing_ok=True)  # unlinked while still locked: a waiting writer sees a new file
        os.close(fd)
        if self.created and not any(self.folder.iterdir()):  # a run that wrote nothing leaves no folder
            self.folder.rmdir()


def writable_folder(path: str | os.PathLike, what: str = "--out") -> Path:
    """`path` as an output folder: ValueError in one line if it is empty, a file, under a file, or cannot be
    created or written; nothing is left behind by the check."""
    if str(path).strip() == "":
        raise ValueError(f"{what} is empty; give a folder, e.g. {what} runs/x")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path} is a file; give a folder")
    first = next(p for p in (path, *path.parents) if p.exists() or p == Path(p.anchor))
    if first.exists() and not first.is_dir():
        raise ValueError(f"{what} {path} is under {first}, which is a file; give a folder")
    import tempfile

    created = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as err:
        raise ValueError(f"{what} {path} cannot be written ({err.strerror or err}); give a folder you can write to") \
            from None
    finally:
        for p in created:  # the check leaves no folder behind
            try:
                p.rmdir()
            except OSError:
                pass
    return path


def check_not_fewer(stamp: str | os.PathLike, finished: list[str], force: bool = False) -> None:
    """Before a report replaces its files: RunFileError if it would read no finished run, or (unless `force`) fewer
    than the report already there read, as its `stamp` (a JSON list of the runs it read) records."""
    stamp = Path(stamp)
    if not finished:
        raise RunFileError(f"no finished runs for {stamp.parent}; run the sweep first (without --report), or give "
                           "the options (--out, --seeds, ...) of the one that made it; nothing was written")
    before = read_json(stamp).get("finished_runs", []) if stamp.exists() else []
    if len(finished) < len(before) and not force:
        lost = sorted(set(before) - set(finished))
        raise RunFileError(f"the report in {stamp.parent} read {len(before)} finished runs, these options find "
                           f"{len(finished)} (not {lost[0]}{' ...' if len(lost) > 1 else ''}); nothing was written: "
                           "give the options that made it, or --force to replace it with less")


def write_stamp(stamp: str | os.PathLike, finished: list[str]) -> None:
    """Record which finished runs a report read (`check_not_fewer` reads it back)."""
    write_json(stamp, {"finished_runs": sorted(finished)})


# ----- checkpoints ---------------------------------------------------------------------------------------------


_ARRAY = "__numpy__"  # a numpy array stored as {_ARRAY: tensor}


def _storable(obj):
    """obj with every numpy array as {_ARRAY: tensor} and every numpy scalar as a Python number."""
    if isinstance(obj, np.ndarray):
        return {_ARRAY: torch.from_numpy(np.ascontiguousarray(obj))}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _storable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_storable(v) for v in obj)
    return obj


def _restored(obj):
    """The inverse of `_storable`."""
    if isinstance(obj, dict):
        if set(obj) == {_ARRAY}:
            return obj[_ARRAY].numpy()
        return {k: _restored(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_restored(v) for v in obj)
    return obj


def _numpy_globals() -> list:
    """The numpy types a checkpoint written before `_storable` needs, and nothing else."""
    from numpy._core.multiarray import _reconstruct, scalar

    return [_reconstruct, scalar, np.ndarray, np.dtype, *(type(np.dtype(t)) for t in
                                                          ("float32", "float64", "int64", "bool", "uint8"))]


def write_atomically(path: Path, state: dict) -> None:
    """torch.save `state` (numpy arrays as tensors) so that a crash mid-write leaves the previous file intact."""
    tmp = Path(path).with_suffix(".tmp")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    torch.save(_storable(state), tmp)
    os.replace(tmp, path)


def save_checkpoint(path: Path, config: dict, counters: dict, parts: dict, episodes_log: list, evals_log: list) -> None:
    """Everything a run needs to go on where it stopped: its config, counters, logs, the state of each of its
    `parts` (`snapshot`) and torch's global generator."""
    write_atomically(path, {"config": config, "counters": dict(counters), **snapshot(parts),
                            "torch_rng": torch.get_rng_state(), "episodes_log": episodes_log, "evals_log": evals_log})


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint.pt or network.pt safely (weights_only=True) -> its dict; CheckpointError, in one line, if
    the file is missing, damaged, asks to run code, or is no platoon checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no such file: {path}; give the checkpoint.pt or network.pt of a training run's "
                              "--out folder")
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds for a damaged or crafted file
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "Weights only load failed" in first:  # a pickle that asks for a global beyond tensors and numpy arrays
            import re

            asked = re.search(r"GLOBAL (\S+)", str(err))
            raise CheckpointError(f"{path} is not a platoon checkpoint: it asks to load "
                                  f"{asked.group(1) if asked else 'an object that is not a tensor'}, which is refused; "
                                  "nothing in it was run") from None
        raise CheckpointError(f"{path} is not a platoon checkpoint or network, or it is damaged (torch cannot "
                              f"read it: {type(err).__name__}: {first[:120]})") from None
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict) or \
            not isinstance(state.get("q_net"), dict):
        raise CheckpointError(f"{path} is not a platoon checkpoint or network (it lacks a config and a q_net)")
    if removed_variants(state["config"]):
        raise CheckpointError(f"{path} is a network of a variant this code no longer builds "
                              f"({removed_variants(state['config'])}); read its run's JSON files instead")
    return _restored(state)


def resume(path: Path, config, parts: dict, read_config) -> tuple[dict, list, list]:
    """Load the checkpoint at `path` into `parts`, after checking it is of the run `config` (a dataclass;
    ``read_config(saved dict)`` reads the saved one) -> (counters, episodes_log, evals_log)."""
    state = load_checkpoint(path)
    missing = [k for k in ("counters", "torch_rng", "episodes_log", "evals_log", *parts)
               if k not in state and parts.get(k) is not None]
    if missing:
        what = "a network.pt (a trained network only)" if set(state) <= {"config", "q_net"} else "damaged"
        raise CheckpointError(f"{path} is {what}, not a checkpoint to resume from (it lacks {', '.join(missing)});"
                              " delete it to start the run over, or use another --out folder")
    try:
        saved = read_config(state["config"])
    except (KeyError, ValueError, TypeError) as err:
        raise CheckpointError(f"{path}: its config is invalid ({err.args[0] if isinstance(err, KeyError) else err})"
                              "; delete it to start the run over") from None
    check_same_run(path, asdict(saved), asdict(config))
    counters, logs = state["counters"], (state["episodes_log"], state["evals_log"])
    if not (isinstance(counters, dict) and all(isinstance(counters.get(k), int) and counters[k] >= 0
                                               for k in ("episode", "step", "gradient_steps"))
            and all(isinstance(log, list) and all(isinstance(r, dict) for r in log) for log in logs)
            and len(logs[0]) == counters["episode"]):
        raise CheckpointError(f"{path}: its counters or logs are damaged; delete it to start the run over")
    try:
        restore(state, parts)
        torch.set_rng_state(state["torch_rng"])
    except Exception as err:  # wrong shapes, dtypes or RNG states: torch and numpy raise many kinds
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(f"{path}: its saved state does not fit this run ({type(err).__name__}: {first[:120]})"
                              "; delete it to start the run over") from None
    return counters, *logs


def start_logs(out: Path, config: dict, fields: list[str], episodes_log: list[dict], evals_log: list[dict]) -> None:
    """A run folder ready to log: config.json written, the CSVs rewritten from the checkpoint's own logs (rows
    logged after the last checkpoint go; rows a kill cut off or doubled come back as they were)."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", config)
    write_csv(out / "episodes.csv", fields, episodes_log)
    write_csv(out / "evals.csv", EVAL_FIELDS, evals_log)


def check_same_run(path: Path, saved: dict, current: dict) -> None:
    """Refuse to resume from a checkpoint of other settings: all fields but the budget (episodes) must agree."""
    diff = sorted(k for k in (saved.keys() | current.keys()) - {"episodes"} if saved.get(k) != current.get(k))
    if diff:
        detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs now {current.get(k)!r}" for k in diff)
        raise CheckpointError(f"checkpoint {path} belongs to a different run ({detail}); use another --out folder "
                              "or the same settings")


def snapshot(parts: dict) -> dict:
    """The state of each part of a run, by name: a module, optimiser or buffer's state_dict(), a torch
    Generator's state, a numpy Generator's bit_generator.state (None parts are left out)."""
    state = {}
    for name, part in parts.items():
        if isinstance(part, torch.Generator):
            state[name] = part.get_state()
        elif isinstance(part, np.random.Generator):
            state[name] = part.bit_generator.state
        elif part is not None:
            state[name] = part.state_dict()
    return state


def restore(state: dict, parts: dict) -> None:
    """The inverse of `snapshot`: load each part's state from `state`, in place."""
    for name, part in parts.items():
        if isinstance(part, torch.Generator):
            part.set_state(state[name])
        elif isinstance(part, np.random.Generator):
            part.bit_generator.state = state[name]
        elif part is not None:
            part.load_state_dict(state[name])
