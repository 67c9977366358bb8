"""What a committed figure was drawn from: its inputs, in a JSON file beside it (`<figure>.inputs.json`).

A notebook in full mode `record`s, beside each figure it saves, the inputs it read: the defaults of its step (a
dataclass of settings, the named scenes) and the notebook that drew it. `tests/test_figures.py` recomputes each
figure's inputs from today's code, so a figure whose defaults changed fails until its notebook redraws it. The
reports' figures record the runs they read instead (`<figures>/report.runs.json`, `platoon.runs.write_stamp`).
This module imports nothing from the package, so any step can use it.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path


def plain(value):
    """`value` as JSON would give it back: dataclasses as dicts, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value, default=plain))


def inputs_path(figure: str | os.PathLike) -> Path:
    """figures/05_evaluation.png -> figures/05_evaluation.inputs.json"""
    return Path(figure).with_suffix(".inputs.json")


def record(figure: str | os.PathLike, notebook: str, **inputs) -> Path:
    """Write what `figure` was drawn from beside it: {"notebook": its notebook, "inputs": {name: value}}."""
    path = inputs_path(figure)
    path.write_text(json.dumps({"notebook": notebook, "inputs": plain(inputs)}, indent=2, sort_keys=True) + "\n")
    return path


def recorded(figure: str | os.PathLike) -> dict | None:
    """What `figure` records it was drawn from, or None if it records nothing."""
    path = inputs_path(figure)
    return json.loads(path.read_text()) if path.exists() else None
