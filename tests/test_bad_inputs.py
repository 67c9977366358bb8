"""Bad input, crafted files and kills: every bad setting or file is one line on stderr, exit 2, and leaves the
folder as it was; no file runs code; one writer per run folder; a killed sweep leaves no worker and resumes with
one row per episode; a report never replaces one that read more runs."""
import base64
import csv
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
from test_madqn import one_line_error as one_line  # exit 2, one line on stderr, no traceback

from platoon.__main__ import main
from platoon.madqn import TrainConfig, train
from platoon.settings import merge

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(demo_episodes=0, episodes=2, warmup_steps=5, batch_size=8, eval_every=0, checkpoint_every=1,
            env_config={"duration": 3})
TINY_SET = [f"{k}={json.dumps(v)}" for k, v in TINY.items() if k != "episodes"]
SB3_RUN = ROOT / "results" / "study" / "low-sb3-dqn-reference-learner" / "seed0"


def digest(folder: Path) -> dict:
    """Every file under `folder` (a folder's own entry too), by relative path -> sha256."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished tiny training run: config.json, CSVs, checkpoint.pt (episodes 2)."""
    out = tmp_path_factory.mktemp("run") / "run"
    train(TrainConfig.from_dict(merge({}, TINY)), out, progress=False)  # as `train --set` merges env_config
    return out


def crafted(path: Path, config, q_net=None) -> Path:
    """A network.pt that torch reads with weights_only=True but whose content is wrong."""
    net = TrainConfig(**TINY)
    from platoon.madqn import q_network

    torch.save({"config": config, "q_net": q_network(net).state_dict() if q_net is None else q_net}, path)
    return path


def good_config() -> dict:
    return asdict(TrainConfig(**TINY))


# (argv with {t} for the test's folder, a fragment of the expected line)
SETTINGS = [
    (["train", "--out", "", "--episodes", "1"], "--out is empty"),
    (["train", "--out", "{t}/r", "--set", "lr=Infinity"], "lr must be a finite number"),
    (["train", "--out", "{t}/r", "--set", "lr=abc"], "lr must be a finite number, got 'abc'"),
    (["train", "--out", "{t}/r", "--set", "gamma=true"], "gamma must be a finite number"),
    (["train", "--out", "{t}/r", "--set", "gamma=1.5"], "gamma must be in (0, 1]"),
    (["train", "--out", "{t}/r", "--set", "eval_seeds=[]"], "eval_seeds must be a non-empty list"),
    (["train", "--out", "{t}/r", "--set", "eval_seeds=5"], "eval_seeds must be a list of whole numbers"),
    (["train", "--out", "{t}/r", "--set", "batch_size=1.5"], "batch_size must be a whole number"),
    (["train", "--out", "{t}/r", "--set", "torch_threads=0"], "torch_threads must be > 0"),
    (["train", "--out", "{t}/r", "--set", "buffer_capacity=1e11"], "buffer_capacity must be <="),
    (["train", "--out", "{t}/r", "--set", "episodes=1e30"], "episodes must be <= 10000"),
    (["train", "--out", "{t}/r", "--episodes", "0"], "episodes must be > 0"),
    (["train", "--out", "{t}/r", "--episodes", "1e30"], "invalid int value"),
    (["train", "--out", "{t}/r", "--seed", "99999999999999999999999"], "seed must be in [0, 2147483648)"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"duration": -5}'], "duration must be a whole number in [1,"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"duration": 0}'], "duration must be a whole number in [1,"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"duration": 1e12}'], "duration must be a whole number"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"duration": "long"}'], "duration must be a whole number"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"lanes_count": 0}'], "lanes_count must be a whole number"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"vehicles_count": 1000000000}'], "vehicles_count must be"),
    (["train", "--out", "{t}/r", "--set", 'env_config={"av_flags": 1}'], "av_flags must be true or false"),
    (["train", "--out", "{t}/afile"], "is a file; give a folder"),
    (["train", "--out", "{t}/afile/x"], "which is a file"),
    (["train", "--out", "/proc/platoon-run"], "cannot be written"),
    (["evaluate", "--policy", "scripted", "--seeds", "0-100000000000"], "at most 100_000 seeds"),
    (["study", "--episodes", "0", "--cells", "paper-scene", "--out", "{t}/s"], "--episodes must be >= 1"),
    (["compare", "--episodes", "0", "--out", "{t}/c", "--figures", "{t}/f"], "--episodes must be >= 1"),
    (["compare", "--out", "{t}/c", "--figures", "{t}/afile"], "--figures {t}/afile is a file"),
    (["explore", "--report", "--out", "{t}/nothing"], "no finished runs in"),
    (["explore", "--out", "{t}/afile/e"], "which is a file"),
    (["bench", "env", "--steps", "0"], "--steps: must be a whole number >= 1"),
    (["bench", "train", "--episodes", "-2"], "--episodes: must be a whole number >= 1"),
    (["bench", "learn", "--steps", "-1"], "--steps: must be a whole number >= 1"),
]


@pytest.mark.parametrize("argv, message", SETTINGS, ids=[" ".join(a)[:60] for a, _ in SETTINGS])
def test_every_bad_setting_is_one_line_and_writes_nothing(tmp_path, capsys, argv, message):
    (tmp_path / "afile").write_text("not a folder\n")
    before = digest(tmp_path)
    err = one_line(capsys, [a.replace("{t}", str(tmp_path)) for a in argv])
    assert message.replace("{t}", str(tmp_path)) in err
    assert digest(tmp_path) == before


def test_ray_missing_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an environment without requirements-ray.txt has
    err = one_line(capsys, ["study", "--backend", "ray", "--cells", "paper-scene", "--out", str(tmp_path / "s")])
    assert "pip install -r requirements-ray.txt" in err and not (tmp_path / "s").exists()


CRAFTED_NETWORKS = {  # name -> (the network.pt's config, its q_net (None: the right one), a fragment of the line)
    "config a list": ([1, 2], None, "lacks a config and a q_net"),
    "unknown key": ({**good_config(), "colour": "red"}, None, "unknown TrainConfig key"),
    "wrong type": ({**good_config(), "lr": "fast"}, None, "lr must be a finite number"),
    "wrong shapes": (good_config(), {"presence.weight_mu": torch.zeros(3, 3)}, "not a network this code can load"),
    "10^9 vehicles": ({**good_config(), "env_config": {"vehicles_count": 10**9}}, None, "vehicles_count must be"),
    "bad env value": ({**good_config(), "env_config": {"duration": "long"}}, None, "duration must be"),
}


@pytest.mark.parametrize("name", CRAFTED_NETWORKS)
@pytest.mark.parametrize("command", ["evaluate", "diagnose"])
def test_a_crafted_network_is_one_line_naming_the_file(tmp_path, capsys, name, command):
    config, q_net, message = CRAFTED_NETWORKS[name]
    path = crafted(tmp_path / "network.pt", config, q_net)
    before = digest(tmp_path)
    err = one_line(capsys, [command, "--checkpoint", str(path), "--seeds", "200"])
    assert message in err and str(path) in err and digest(tmp_path) == before


def resume_copy(finished_run: Path, tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    return run


def train_more(run: Path) -> list[str]:
    return ["train", "--out", str(run), "--episodes", "3", "--set", *TINY_SET]


@pytest.mark.parametrize("damage, message", [
    (lambda s: s | {"torch_rng": torch.zeros(3, dtype=torch.uint8)}, "does not fit this run"),
    (lambda s: s | {"replay": {"obs": torch.zeros(1)}}, "does not fit this run"),
    (lambda s: {"config": s["config"], "q_net": s["q_net"]}, "is a network.pt (a trained network only), not a "
                                                              "checkpoint to resume from"),
    (lambda s: s | {"config": {**s["config"], "gamma": True}}, "its config is invalid (gamma must be"),
    (lambda s: s | {"counters": {"episode": "two"}}, "counters or logs are damaged"),
], ids=["torch_rng", "replay shapes", "a network.pt", "config types", "counters"])
def test_a_damaged_checkpoint_is_refused_in_one_line_before_anything_is_written(finished_run, tmp_path, capsys,
                                                                                damage, message):
    run = resume_copy(finished_run, tmp_path)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save(damage(state), run / "checkpoint.pt")
    before = digest(run)
    err = one_line(capsys, train_more(run))
    assert message in err and "checkpoint.pt" in err and digest(run) == before


def study_copy(finished_run: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    """A study folder whose cell `c` holds one finished tiny run (a config.json a plan accepts), and the report's
    command line for it."""
    from platoon import sweep

    out = tmp_path / "study"
    (run,) = sweep.plan({"low-noisynet-c": {"density": "low", "algo": "noisynet"}}, [0], out, TINY)
    sweep.sweep([run], workers=1, progress=False)
    return run.folder, ["study", "--report", "--cells", "c", "--seeds", "0", "--out", str(out), "--episodes",
                        str(TINY["episodes"]), "--set", *TINY_SET]


def test_crafted_run_files_read_by_a_report_are_one_line_naming_the_file(finished_run, tmp_path, capsys,
                                                                         monkeypatch):
    """config.json that is not JSON, final_eval.json without a finite mean return or with a damaged per-episode
    list, references.json of the wrong shape, a network.pt that asks for code: one line naming the file."""
    from platoon import study_cells

    monkeypatch.chdir(tmp_path)  # where the planted command would touch its file
    monkeypatch.setitem(study_cells.STUDY_CELLS, "c", {})  # the report's cell, a tiny run of the defaults
    folder, report = study_copy(finished_run, tmp_path)
    pristine = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    cases = [("config.json", b"{not json", "cannot be read as JSON"),
             ("final_eval.json", json.dumps({"mean_return": "high"}).encode(), "'mean_return' is missing or not"),
             ("final_eval.json", json.dumps({"mean_return": 1.0, "returns": ["x"]}).encode(), "'returns' is missing"),
             ("untrained_eval.json", b"[1, 2]", "should hold a JSON object")]
    for name, content, message in cases:
        (folder / name).write_bytes(content)
        before = digest(tmp_path)
        err = one_line(capsys, report)
        assert message in err and name in err and digest(tmp_path) == before, err
        (folder / name).write_bytes(pristine[name])
    torch.save({"config": Payload(), "q_net": {}}, folder / "network.pt")
    (folder / "final_eval.json").write_text(json.dumps({"mean_return": 1.0}))  # stale: re-evaluated from network.pt
    before = digest(tmp_path)
    err = one_line(capsys, report)
    assert "refused" in err and "network.pt" in err and not Path("pwned").exists() and digest(tmp_path) == before


class Payload:
    """Unpickling it would touch the file `pwned`: what a crafted file asks for."""

    def __reduce__(self):
        return os.system, ("touch pwned",)


def test_a_crafted_references_file_is_one_line(tmp_path, capsys):
    from platoon import learned, runs

    (tmp_path / "references.json").write_text(json.dumps({"low": {"scene": [], "policies": {"scripted": 3}}}))
    with pytest.raises(runs.RunFileError, match="references.json"):
        learned.read_references(tmp_path)
    with pytest.raises(runs.RunFileError, match="references.json"):
        learned.references({"low": {"density": "low", "env_config": {"duration": 3}}}, tmp_path, seeds=(200,),
                         workers=1, progress=False)


# ----- SB3 models are read as weights, never unpickled ---------------------------------------------------------
def planted_zip(real: Path, path: Path, marker: Path) -> Path:
    """The SB3 model zip `real` with a pickle planted in its data's `_last_obs`: SB3's DQN.load would unpickle it
    (cloudpickle) and so touch `marker`."""
    import zipfile

    import cloudpickle

    class Plant:
        def __reduce__(self):
            return Path.touch, (marker,)

    with zipfile.ZipFile(real) as src, zipfile.ZipFile(path, "w") as dst:
        for item in src.namelist():
            data = src.read(item)
            if item == "data":
                entries = json.loads(data)
                entries["_last_obs"] = {":type:": "<class 'numpy.ndarray'>",
                                        ":serialized:": base64.b64encode(cloudpickle.dumps(Plant())).decode()}
                data = json.dumps(entries).encode()
            dst.writestr(item, data)
    return path


def test_a_planted_sb3_zip_runs_no_code(tmp_path, capsys):
    """Oracle: SB3's own DQN.load runs the planted pickle (the marker appears); the report, which re-evaluates the
    model because its final_eval.json lacks its per-episode records, reads only its weights: no marker."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import DQN

    out = tmp_path / "study"
    run = out / "low-sb3-dqn-reference-learner" / "seed0"
    shutil.copytree(SB3_RUN, run)
    shutil.copy(ROOT / "results" / "study" / "references.json", out / "references.json")
    marker = tmp_path / "pwned"
    planted_zip(SB3_RUN / "sb3_model.zip", tmp_path / "probe.zip", marker)
    DQN.load(tmp_path / "probe.zip", device="cpu")
    assert marker.exists()  # the plant is real
    marker.unlink()
    planted_zip(SB3_RUN / "sb3_model.zip", run / "sb3_model.zip", marker)
    final = json.loads((run / "final_eval.json").read_text())
    (run / "final_eval.json").write_text(json.dumps({k: v for k, v in final.items() if k != "returns"}))
    assert main(["study", "--learner", "sb3-dqn", "--report", "--seeds", "0", "--out", str(out)]) == 0
    assert not marker.exists()
    assert json.loads((run / "final_eval.json").read_text())["returns"] == final["returns"]  # its weights, read


def test_the_sb3_report_reads_its_committed_runs_and_leaves_them_as_they_were(tmp_path):
    """A copy of a committed SB3 run: the report exits 0 and changes none of its files (its untrained evaluation
    is SB3's initial model's, and every evaluation is complete)."""
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "study"
    run = out / "low-sb3-dqn-reference-learner" / "seed0"
    shutil.copytree(SB3_RUN, run)
    shutil.copy(ROOT / "results" / "study" / "references.json", out / "references.json")
    before = digest(run)
    proc = subprocess.run([sys.executable, "-m", "platoon", "study", "--learner", "sb3-dqn", "--report", "--seeds",
                           "0", "--out", str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert digest(run) == before
    cells = [line.split(" | ")[0] for line in (out / "summary-sb3-dqn.md").read_text().splitlines()
             if line.startswith("| low-")]  # the whole study of this learner: its reference-learner cell alone
    assert set(cells) == {"| low-sb3-dqn-reference-learner"} and not (out / "summary.md").exists()


# ----- one writer per run folder; a killed sweep ---------------------------------------------------------------
def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def wait_for(condition, timeout: float = 120.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def test_a_second_writer_is_refused_and_csvs_shorter_or_longer_than_the_checkpoint_are_rebuilt(tmp_path):
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "platoon", "train", "--out", str(run), "--episodes", "3000", "--set", *TINY_SET]
    first = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: (run / "checkpoint.pt").exists(), what="the first writer's checkpoint")
        second = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2 and len(second.stderr.strip().splitlines()) == 1, second.stderr
        assert f"being written by another process (PID {first.pid})" in second.stderr
    finally:
        first.kill()
        first.wait()
    # what a kill leaves: the lock file of a dead writer (stale), rows beyond the checkpoint, a CSV cut to its header
    assert (run / "writer.lock").exists()
    done = torch.load(run / "checkpoint.pt", weights_only=True)["counters"]["episode"]
    with open(run / "episodes.csv") as f:
        header = f.readline()
    (run / "episodes.csv").write_text(header)
    subprocess.run([*argv[:-len(TINY_SET) - 3], "--episodes", str(done + 2), "--set", *TINY_SET], cwd=tmp_path,
                   check=True, capture_output=True, timeout=300)
    assert [int(r["episode"]) for r in rows(run / "episodes.csv")] == list(range(1, done + 3))
    assert not (run / "writer.lock").exists()
    with open(run / "episodes.csv", "a") as f:  # every row twice, as two writers once left it
        f.writelines(open(run / "episodes.csv").readlines()[1:])
    subprocess.run([*argv[:-len(TINY_SET) - 3], "--episodes", str(done + 3), "--set", *TINY_SET], cwd=tmp_path,
                   check=True, capture_output=True, timeout=300)
    assert [int(r["episode"]) for r in rows(run / "episodes.csv")] == list(range(1, done + 4))


def children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_killed_sweep_leaves_no_worker_and_its_rerun_logs_one_row_per_episode(tmp_path):
    out, episodes = tmp_path / "study", 60
    argv = [sys.executable, "-m", "platoon", "study", "--cells", "paper-scene", "--seeds", "0,1", "--workers", "2",
            "--episodes", str(episodes), "--out", str(out), "--set", *TINY_SET]
    sweep = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    logs = [out / "low-noisynet-paper-scene" / f"seed{k}" / "episodes.csv" for k in (0, 1)]
    try:
        wait_for(lambda: all(p.exists() and len(rows(p)) >= 3 for p in logs), what="both workers training")
        workers = [pid for pid in children(sweep.pid) if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text()]
        assert len(workers) >= 2
        sweep.send_signal(signal.SIGKILL)
        sweep.wait()
        wait_for(lambda: not any(alive(pid) for pid in workers), timeout=10, what="the workers to die")
    finally:
        try:
            os.killpg(sweep.pid, signal.SIGKILL)  # whatever is left of the sweep's session, if the test failed
        except ProcessLookupError:
            pass
    assert all(len(rows(p)) < episodes for p in logs)  # killed mid-run
    subprocess.run(argv, cwd=tmp_path, check=True, capture_output=True, timeout=500)
    for log in logs:
        assert [int(r["episode"]) for r in rows(log)] == list(range(1, episodes + 1))


# ----- reports never replace one that read more -----------------------------------------------------------------
def test_a_report_with_fewer_runs_than_the_one_there_writes_nothing_unless_forced(tmp_path, capsys, monkeypatch):
    """The exploration screen's committed summary read 200 runs; a copy of it beside none of the screen's own runs
    with `--seeds 0` finds only seed 0 of the current values (the comparisons' runs: 2 settings x 2 densities x 2
    algorithms) and is refused, and a seed with no runs at all is refused too; --force replaces it. The same for
    the comparison's report."""
    monkeypatch.chdir(ROOT)  # the screen reads the comparisons' folders by their relative paths
    out, figures = tmp_path / "exploration", tmp_path / "figures"
    out.mkdir()
    figures.mkdir()
    for name in ("summary.md", "summary.runs.json"):
        shutil.copy(ROOT / "results" / "exploration" / name, out / name)
    before = digest(tmp_path)
    for seeds, message in (("0", "read 200 finished runs, these options find 8"), ("99", "no finished runs")):
        err = one_line(capsys, ["explore", "--report", "--seeds", seeds, "--out", str(out), "--figures", str(figures)])
        assert message in err and digest(tmp_path) == before, err
    shutil.copy(ROOT / "figures" / "paper" / "report.runs.json", figures / "report.runs.json")
    before = digest(tmp_path)
    err = one_line(capsys, ["compare", "--preset", "paper", "--report", "--seeds", "5", "--figures", str(figures)])
    assert "read 48 finished runs, these options find 6" in err and digest(tmp_path) == before
    assert main(["explore", "--report", "--seeds", "0", "--force", "--out", str(out), "--figures", str(figures)]) == 0
    assert json.loads((out / "summary.runs.json").read_text())["finished_runs"][0].endswith("/seed0")
    assert len(json.loads((out / "summary.runs.json").read_text())["finished_runs"]) == 8


def test_a_study_with_retired_cells_trains_the_others_and_names_the_retired_in_one_line(tmp_path, capsys):
    from platoon import settings, study_cells

    retired = "default+double"
    assert settings.removed_variants(study_cells.STUDY_CELLS[retired])
    code = main(["study", "--cells", f"{retired},paper-scene", "--seeds", "0", "--episodes", "1", "--workers", "1",
                 "--out", str(tmp_path), "--set", *TINY_SET])
    out = capsys.readouterr().out
    assert code == 0 and (tmp_path / "low-noisynet-paper-scene" / "seed0" / "final_eval.json").exists()
    named = [line for line in out.splitlines() if "variants the code no longer has" in line]
    assert len(named) == 1 and f"low-noisynet-{retired}" in named[0]
    assert not (tmp_path / f"low-noisynet-{retired}").exists()
