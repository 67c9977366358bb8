"""Test configuration: every test and every notebook kernel runs in quick mode, and none may touch the committed
outputs: a test run that changes, adds or removes a file under figures/ or results/ fails."""
import hashlib
import os
from pathlib import Path

import pytest

os.environ["PLATOON_QUICK"] = "1"
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parent
GUARDED = ("figures", "results")  # written by full-mode runs only; quick mode writes to temporary folders
UNGUARDED = ("checkpoint.pt",)  # git-ignored resumable state inside results/ (.gitignore)
_BEFORE = pytest.StashKey[dict]()  # the digests at the start of the session


def _digests() -> dict[str, str]:
    """sha256 of every file under the guarded folders (those that exist), by path relative to the repo root."""
    digests = {}
    for folder in GUARDED:
        for path in sorted((ROOT / folder).rglob("*")):
            if path.is_file() and path.name not in UNGUARDED and path.suffix != ".tmp":
                digests[path.relative_to(ROOT).as_posix()] = hashlib.sha256(path.read_bytes()).hexdigest()
    return digests


def pytest_sessionstart(session):
    session.config.stash[_BEFORE] = _digests()


def pytest_sessionfinish(session, exitstatus):
    before = session.config.stash.get(_BEFORE, None)
    if before is None:
        return
    after = _digests()
    changed = sorted(p for p in before.keys() & after.keys() if before[p] != after[p])
    added, removed = sorted(after.keys() - before.keys()), sorted(before.keys() - after.keys())
    if not (changed or added or removed):
        return
    lines = [f"the test run modified the committed outputs under {' and '.join(f'{g}/' for g in GUARDED)}:"]
    lines += [f"  changed: {p}" for p in changed] + [f"  added:   {p}" for p in added]
    lines += [f"  removed: {p}" for p in removed]
    lines.append("quick mode (PLATOON_QUICK=1) must write to a temporary folder; restore the files before committing")
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line("")
        for line in lines:
            reporter.write_line(line, red=True, bold=True)
    else:
        print("\n".join(lines))
    session.exitstatus = pytest.ExitCode.TESTS_FAILED

