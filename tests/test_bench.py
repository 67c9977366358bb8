"""The benchmarks of platoon/bench.py: they run, leave no side effects, and time variants that compute the same."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from platoon import bench, study
from platoon.bench import IdentityNoisyLinear, bench_acting, bench_noise, format_table, time_acting, time_noise
from platoon.noisy import NoisyLinear

ROOT = Path(__file__).resolve().parents[1]
ACTING_STUDY = ROOT / "results" / "acting-study"  # committed, run by the former loop of `bench acting --learning`
TINY = dict(demo_episodes=20, demo_pretrain_steps=2,
            warmup_steps=5, batch_size=8, checkpoint_every=1, env_config={"duration": 4})  # as tests/test_study.py


def files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_time_noise_runs_and_restores_threads(capsys):
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    result = time_noise({"tiny": ((3, 2),)}, batches=(1, 2), repeats=1, target_s=1e-4)
    assert torch.get_num_threads() == threads and torch.equal(torch.get_rng_state(), rng)  # no side effects
    assert [r["batch"] for r in result["rows"]] == [None, 1, 2]
    for r in result["rows"]:
        assert r["factorised_s"] > 0 and r["independent_s"] > 0
        assert r["ratio"] == pytest.approx(r["independent_s"] / r["factorised_s"])
    assert "tiny" in format_table(result)
    with pytest.raises(ValueError, match="repeats must be a positive int"):
        time_noise(repeats=0)
    for argv in (["--repeats", "x"], ["--repeats", "0"], ["--target-ms", "-1"]):
        with pytest.raises(SystemExit):
            bench_noise(argv)
    assert "repeats must be a positive int" in capsys.readouterr().err



def test_time_acting_times_both_variants():
    seconds = time_acting(repeats=1, calls=3)
    assert set(seconds) == {"loop", "batched"} and all(v > 0 for v in seconds.values())


def test_acting_learning_runs_on_the_sweep_runner_and_resumes(tmp_path, monkeypatch, capsys):
    """`bench acting --learning` with tiny budgets. Oracles: the sweep runner's own layout and files (the former loop
    of this bench wrote neither network.pt nor untrained_eval.json, and evaluated on 100-119), the table's figures
    from the runs' final_eval.json; a second call trains nothing and rewrites nothing."""
    monkeypatch.setattr(bench, "ACTING_CELL", {**bench.ACTING_CELL, **TINY})
    monkeypatch.setattr(bench, "time_acting", lambda: {"loop": 1e-3, "batched": 2e-4})
    argv = ["--learning", "0-1", "--episodes", "3", "--workers", "2", "--out", str(tmp_path)]
    assert bench_acting(argv) == 0
    printed = capsys.readouterr().out
    runs = bench.acting_runs([0, 1], tmp_path, 3)
    assert [(r.cell, r.seed) for r in runs] == [("loop", 0), ("loop", 1), ("batched", 0), ("batched", 1)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["batched", "loop", "summary.md"]
    for run in runs:
        assert run.folder == tmp_path / run.cell / f"seed{run.seed}"
        assert sorted(files(run.folder)) == sorted(study.RUN_FILES)  # and checkpoint.pt deleted: finished
        assert json.loads((run.folder / "config.json").read_text())["per_agent_noise"] == run.cell
        final = study.final_eval(run)
        assert final["cell"] == run.cell and final["eval_seeds"] == list(study.FINAL_EVAL_SEEDS)
    summary = (tmp_path / "summary.md").read_text()
    assert printed.endswith(summary) and "loop / batched: 5.0x" in printed
    assert "3 episodes, training seeds 0-1; greedy evaluation on held-out seeds 200-219" in summary
    for variant in bench.VARIANTS:
        finals = [study.final_eval(r) for r in runs if r.cell == variant]
        assert f"| {variant} | 2 | {sum(f['training_crashes'] <= 0.8 * 3 for f in finals)} | " \
               f"{sum(f['collision_rate'] <= 0.2 for f in finals)} | " \
               f"{np.mean([f['collision_rate'] for f in finals]):.2f} [" in summary
    before = files(tmp_path)
    assert bench_acting(argv) == 0  # resumes: every run finished, nothing trained again
    assert files(tmp_path) == before and capsys.readouterr().out == printed


def test_committed_acting_study_reads_back_to_its_summary():
    """The committed runs (the former loop's layout, evaluated on 100-119) are read by the sweep runner as finished
    runs, and give its summary.md again, byte for byte; nothing under results/ is written."""
    before = files(ACTING_STUDY)
    runs = bench.acting_runs(range(16), ACTING_STUDY)
    assert all(study.is_done(r) for r in runs)
    assert bench.format_acting(bench.acting_study(runs, progress=False), runs) + "\n" == \
        (ACTING_STUDY / "summary.md").read_text()
    assert files(ACTING_STUDY) == before


def _other_settings(out: Path) -> None:
    """A committed run's config.json with another learning rate, where seed 0 of the loop variant goes."""
    config = json.loads((ACTING_STUDY / "loop" / "seed0" / "config.json").read_text()) | {"lr": 0.1}
    (out / "loop" / "seed0").mkdir(parents=True)
    (out / "loop" / "seed0" / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize("argv, setup, match", [
    (["--learning", "x"], None, "seeds must look like"),
    (["--learning", "0-1", "--episodes", "0"], None, "episodes must be > 0"),
    (["--learning", "0-1", "--workers", "0"], None, "--workers takes a number"),
    (["--learning", "0-1"], _other_settings, "holds a run of other settings"),
    (["--learning", "0-16", "--out", str(ACTING_STUDY)], None, "other held-out seeds"),  # 100-119 and 200-219 mixed
])
def test_bench_acting_rejects_bad_input_in_one_line_before_any_work(tmp_path, monkeypatch, capsys, argv, setup,
                                                                     match):
    monkeypatch.setattr(bench, "time_acting", lambda: pytest.fail("timed before the input was checked"))
    out = tmp_path / "out"
    if setup:
        setup(out)
    before = files(tmp_path), files(ACTING_STUDY)
    with pytest.raises(SystemExit) as exit_:
        bench_acting(["--out", str(out), *argv])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and match in err and len(err.strip().splitlines()) == 1
    assert (files(tmp_path), files(ACTING_STUDY)) == before  # nothing written


def test_identity_variant_computes_the_same_layer():
    """The bench's fewer-ops variant must be the same function: μ_w x + μ_b + b ⊙ (σ_w (a ⊙ x) + σ_b) equals
    (μ_w + σ_w ⊙ b aᵀ) x + μ_b + σ_b ⊙ b for the same draw, in value and in gradient."""
    torch.manual_seed(0)
    plain, ident = NoisyLinear(7, 3), IdentityNoisyLinear(7, 3)
    ident.load_state_dict(plain.state_dict())
    plain.reset_noise(torch.Generator().manual_seed(1))
    ident.reset_noise(torch.Generator().manual_seed(1))  # ε_in (7), then ε_out (3): the same numbers
    x = torch.randn(5, 7)
    y1, y2 = plain(x), ident(x)
    torch.testing.assert_close(y1, y2)
    y1.sum().backward()
    y2.sum().backward()
    for a, b in zip(plain.parameters(), ident.parameters()):
        torch.testing.assert_close(a.grad, b.grad)
    assert np.isfinite(y2.detach().numpy()).all()
