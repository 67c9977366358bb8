"""Step 5, its bookkeeping: a training run's folder, its CSV logs, its checkpoints, and configs saved by older code.

Nothing here is Alg. 1; `platoon.madqn.train` calls it so that a run survives a crash or Ctrl-C, and the
sweep runner (step 6) and the comparison (step 7) read its named settings (`PRESETS`). A run folder holds

    config.json    the run's TrainConfig
    episodes.csv   one row per training episode (`episode_fields`), appended and flushed as it ends
    evals.csv      the periodic greedy evaluations (`EVAL_FIELDS`; the paper's Fig. 4)
    checkpoint.pt  everything needed to go on exactly where the run stopped, every `checkpoint_every` episodes

Resuming truncates the CSVs to the episodes of the checkpoint, so a resumed run logs what an uninterrupted one
would. Checkpoints are read with ``torch.load(..., weights_only=True)``: a file from elsewhere can hold tensors,
numbers, strings and containers of them, never code. numpy arrays are stored as tensors (`save_checkpoint`);
checkpoints written before that hold numpy arrays, and exactly the numpy types they need are allowed.
"""
from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from platoon.env import DEFAULT_ENV_CONFIG, PAPER_ENV_CONFIG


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


def truncate_csv(path: Path, fields: list[str], episodes_done: int) -> None:
    """Keep the header and the rows of episodes <= episodes_done (rows logged after the last checkpoint go)."""
    rows = []
    if path.exists():
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["episode"]) <= episodes_done]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)


def append_row(path: Path, fields: list[str], row: dict) -> None:
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fields).writerow(row)
        f.flush()


# ----- checkpoints ---------------------------------------------------------------------------------------------
class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read, or that belongs to another run."""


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
    if not isinstance(state, dict) or "config" not in state or "q_net" not in state:
        raise CheckpointError(f"{path} is not a platoon checkpoint or network (it lacks a config and a q_net)")
    if removed_variants(state["config"]):
        raise CheckpointError(f"{path} is a network of a variant this code no longer builds "
                              f"({removed_variants(state['config'])}); read its run's JSON files instead")
    return _restored(state)


def resume(path: Path, config, parts: dict, read_config) -> tuple[dict, list, list]:
    """Load the checkpoint at `path` into `parts`, after checking it is of the run `config` (a dataclass;
    ``read_config(saved dict)`` reads the saved one) -> (counters, episodes_log, evals_log)."""
    state = load_checkpoint(path)
    check_same_run(path, asdict(read_config(state["config"])), asdict(config))
    restore(state, parts)
    torch.set_rng_state(state["torch_rng"])
    return state["counters"], state["episodes_log"], state["evals_log"]


def start_logs(out: Path, config: dict, fields: list[str], episodes_done: int) -> None:
    """A run folder ready to log: config.json written, the CSVs cut to the episodes of its checkpoint."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config, indent=2))
    truncate_csv(out / "episodes.csv", fields, episodes_done)
    truncate_csv(out / "evals.csv", EVAL_FIELDS, episodes_done)


def check_same_run(path: Path, saved: dict, current: dict) -> None:
    """Refuse to resume from a checkpoint of other settings: all fields but the budget (episodes) must agree."""
    diff = sorted(k for k in (saved.keys() | current.keys()) - {"episodes"} if saved.get(k) != current.get(k))
    if diff:
        detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs now {current.get(k)!r}" for k in diff)
        raise CheckpointError(f"checkpoint {path} belongs to a different run ({detail}); use another --out folder "
                              "or the same settings")


# ----- a run's settings: named presets, merging, and configs saved by older code -------------------------------
# Named settings, as TrainConfig fields on top of the defaults. "paper": the paper-literal setting (its scene, the
# literal r_h, no AV safety layer, no demonstrations), spelled out so that it stays reproducible when defaults
# change. "dqfd-20": the default of step 6's first choice (20 demonstration episodes, a quarter of each minibatch).
# "<setting>-before-screen": a setting with the exploration it had before step 6's exploration screen chose (σ0 0.5,
# ε 1 -> 0.05 over 100 episodes), the settings of the earlier comparison kept as its record. "paper" explores as
# step 6's exploration screen chose for it (results/exploration/summary.md): σ0 0.05, ε 1 -> 0.1 over 100 episodes.
# "dqfd-20" ran before that screen too, so it keeps BEFORE_SCREEN whatever TrainConfig's exploration is.
BEFORE_SCREEN = {"sigma0": 0.5, "eps_end": 0.05, "eps_decay_episodes": 100}
PAPER = {"episodes": 200, "demo_episodes": 0, "env_config": PAPER_ENV_CONFIG}
PAPER_EXPLORATION = {"sigma0": 0.05, "eps_end": 0.1, "eps_decay_episodes": 100}
PRESETS = {
    "default": {},
    "paper": {**PAPER, **PAPER_EXPLORATION},
    "paper-before-screen": {**PAPER, **BEFORE_SCREEN},
    "default-before-screen": dict(BEFORE_SCREEN),
    "dqfd-20": {"demo_episodes": 20, "demo_fraction": 0.25, **BEFORE_SCREEN},
}


def merge(values: dict, overrides: dict | None) -> dict:
    """`values` updated by `overrides`; nested dicts (env_config, its reward) merge key by key. A missing
    env_config in `values` stands for the default, DEFAULT_ENV_CONFIG."""
    def deep(base: dict, new: dict) -> dict:
        return {**base, **{k: deep(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
                           for k, v in new.items()}}

    values = {**values}
    if overrides and "env_config" in overrides:
        values.setdefault("env_config", DEFAULT_ENV_CONFIG)
    return deep(values, overrides or {})



# Fields older configs lack, and what their absence meant: DQfD was off before it became the default.
ABSENT_MEANS = {"demo_episodes": 0}
# Fields older configs may hold that TrainConfig no longer has (step 6's screen showed none of these variants
# helps), each with the value that is today's only behaviour. A run with another value is read, never trained.
REMOVED = {"optimizer": "adam", "per_agent_noise": "batched", "noise_hold": 1, "double": False, "dueling": False,
           "loss": "mse", "network": "fig3", "eps_decay_steps": 0}


def removed_variants(values: dict) -> dict:
    """The removed fields a saved config sets to something other than today's behaviour ({} for most runs)."""
    return {k: v for k, v in values.items() if k in REMOVED and v != REMOVED[k]}


def with_defaults(values: dict, defaults: dict) -> dict:
    """A saved config (config.json, a checkpoint's) as today's fields: the fields added since it was written
    filled in with what they meant then (ABSENT_MEANS, else `defaults`), the removed ones dropped."""
    merged = {**defaults, **ABSENT_MEANS, **values}
    return {k: v for k, v in merged.items() if k not in REMOVED}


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
