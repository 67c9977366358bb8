"""Step 6: the sweep runner: input checked before any work, runs resumable after Ctrl-C, backends agree."""
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from platoon import (compare, evaluation, exploration, figures, learned, madqn, scenes, settings, stats, study,
                     study_cells, sweep)
from platoon.evaluation import evaluate, greedy_policy
from platoon.madqn import TrainConfig, load_network
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.settings import PRESETS

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(demo_episodes=20, demo_pretrain_steps=2,
            episodes=3, warmup_steps=5, batch_size=8, eval_every=0, checkpoint_every=1,
            env_config={"duration": 4})
TINY_ARGS = ["--episodes", str(TINY["episodes"]), "--set",  # TINY, spelled as the CLI takes it
             *(f"{key}={json.dumps(value)}" for key, value in TINY.items() if key != "episodes")]


def without_twin(metrics: dict) -> dict:
    """An evaluation file's content as sweeps wrote it before each run evaluated itself unshielded too."""
    return {k: v for k, v in metrics.items() if k != "unshielded"}


def strip_twins(run) -> None:
    """A finished run's evaluation files as sweeps left them before each run evaluated itself unshielded too."""
    for name in ("final_eval.json", "untrained_eval.json", "pretrained_eval.json"):
        if (run.folder / name).exists():
            (run.folder / name).write_text(json.dumps(without_twin(json.loads((run.folder / name).read_text()))))


def same(a, b) -> bool:
    """Equality in which nan equals nan (an own-lane overtake rate with no own-lane HDV is nan)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def default_sigint() -> None:
    """In the child, before exec: SIGINT's default action, which a terminal's foreground job has even when this
    test session was started in the background (where the shell ignores SIGINT for it and its children)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_cells_algo_gridand_env_config_merge():
    cells = study.grid({"a": {"env_config": {"duration": 4}}}, densities=("low", "high"), algos=("madqn",))
    assert cells == {"low-madqn-a": {"env_config": {"duration": 4}, "density": "low", "algo": "madqn"},
                     "high-madqn-a": {"env_config": {"duration": 4}, "density": "high", "algo": "madqn"}}
    # a cell that names its algorithm is gridded with that one only
    assert list(study.grid({"b": {"algo": "madqn"}}, algos=("noisynet", "madqn"))) == ["low-madqn-b"]
    merged = settings.merge({"env_config": {"duration": 4, "density": "low"}}, {"env_config": {"duration": 9}, "lr": 1})
    assert merged == {"env_config": {"duration": 9, "density": "low"}, "lr": 1}
    # no env_config in the base: the override goes on top of the default scene; nested dicts merge key by key
    assert settings.merge({}, {"env_config": {"duration": 9}}) == {"env_config": {**DEFAULT_ENV_CONFIG, "duration": 9}}
    assert settings.merge({"env_config": {"reward": {"penalty_only": True}}},
                       {"env_config": {"reward": {"k1": 0.5}}}) == {"env_config": {"reward": {"penalty_only": True,
                                                                                             "k1": 0.5}}}
    assert settings.merge({"lr": 1}, {"seed": 2}) == {"lr": 1, "seed": 2}  # no env_config given: none added


def test_study_cells_are_explicit_deviations_from_the_paper_scene():
    """Every screening cell names its whole env_config (so a change of the defaults cannot change a cell); the
    paper-literal cell is make_env's own scene."""
    assert all("env_config" in values for values in study_cells.STUDY_CELLS.values())
    assert study_cells.STUDY_CELLS["paper-scene"]["env_config"] == {}


@pytest.mark.parametrize("cells, seeds, overrides, match", [
    ({"a": {"learning_rate": 1}}, [0], None, "unknown TrainConfig key"),
    ({"a": {"density": "rush"}}, [0], None, "density must be one of"),
    ({"a": {"algo": "ppo"}}, [0], None, "algo must be one of"),
    ({"a": {}}, [], None, "no seeds"),
    ({"a": {}}, [0], {"env_config": {"densty": "low"}}, "unknown config key"),
    ({"a": {}}, [0], {"eval_seeds": [200]}, "overlap the held-out scenes 200-219"),
])
def test_plan_rejects_bad_input_and_writes_nothing(tmp_path, cells, seeds, overrides, match):
    with pytest.raises((KeyError, ValueError), match=match):
        sweep.plan(cells, seeds, tmp_path / "out", overrides)
    assert not (tmp_path / "out").exists()


def test_sweep_writes_small_files_skips_finished_runs_and_refuses_other_settings(tmp_path):
    """Oracle for final_eval.json: evaluate() on the held-out seeds with the network read back from network.pt."""
    runs = sweep.plan({"a": {}}, [0, 1], tmp_path, TINY)
    finals = sweep.sweep(runs, workers=2, progress=False)
    for run, final in zip(runs, finals):
        assert sorted(files(run.folder)) == sorted(sweep.RUN_FILES)  # checkpoint.pt deleted once finished
        q_net, config = madqn.load_network(run.folder / "network.pt")
        again = evaluate(greedy_policy(q_net), config.density, evaluation.HELD_OUT_SEEDS, config.env_config)
        assert same({k: final[k] for k in again}, again) and final["eval_seeds"] == list(range(200, 220))
        start = evaluate(greedy_policy(madqn.untrained_network(config)), config.density, evaluation.HELD_OUT_SEEDS,
                         config.env_config)
        assert same({k: sweep.untrained_eval(run)[k] for k in start}, start)
    before = files(tmp_path)
    assert sweep.sweep(sweep.plan({"a": {}}, [0, 1], tmp_path, TINY), progress=False) == finals
    assert files(tmp_path) == before  # nothing retrained, nothing rewritten
    with pytest.raises(ValueError, match="other settings"):
        sweep.plan({"a": {}}, [0], tmp_path, {**TINY, "lr": 0.1})
    assert files(tmp_path) == before


def test_a_run_without_demonstrations_is_the_same_run_whatever_its_dqfd_fields(tmp_path):
    """The DQfD fields do nothing without demonstrations, so a run saved before a DQfD default changed (e.g. a
    paper-preset run, demo_fraction 0.25) stays the same run; with demonstrations a changed field is another run."""
    def saved(values: dict) -> Path:
        folder = tmp_path / values["name"] / "seed0"
        folder.mkdir(parents=True)
        config = TrainConfig.from_dict({k: v for k, v in values.items() if k != "name"})
        (folder / "config.json").write_text(json.dumps({**asdict(config), "demo_fraction": 0.3, "demo_margin": 9.0}))
        return folder
    saved({"name": "none", "demo_episodes": 0})
    saved({"name": "some", "demo_episodes": 20})
    assert len(sweep.plan({"none": {"demo_episodes": 0}}, [0], tmp_path)) == 1
    with pytest.raises(ValueError, match="other settings"):
        sweep.plan({"some": {"demo_episodes": 20}}, [0], tmp_path)
    with pytest.raises(ValueError, match="other settings"):  # demonstrations on: another run
        sweep.plan({"none": {"demo_episodes": 5}}, [0], tmp_path)


def test_the_default_setting_is_the_second_choice_and_every_committed_run_keeps_its_settings():
    """Step 6's second choice: TrainConfig's defaults, with the exploration before the exploration screen (preset
    default-before-screen), are the cell `study_cells.CHOSEN` (100 demonstration episodes, half of each minibatch), so
    its study runs and the record's are the same runs; the previous default is the preset dqfd-20. Every committed
    study cell and comparison plans against its saved config.json unchanged."""
    chosen = TrainConfig.from_dict(settings.merge(study_cells.STUDY_CELLS[study_cells.CHOSEN], {}))
    before_screen = TrainConfig.from_dict(settings.merge(PRESETS["default-before-screen"], {}))
    assert sweep._comparable(asdict(chosen)) == sweep._comparable(asdict(before_screen))
    assert (TrainConfig().demo_episodes, TrainConfig().demo_fraction) == (100, 0.5)
    off = {"store_proposed": False, "veto_penalty": 0.0, "gap_keeping_penalty": 0.0, "unshielded_episodes": 0}
    assert PRESETS["dqfd-20"] == {"demo_episodes": 20, "demo_fraction": 0.25, "sigma0": 0.5, "eps_end": 0.05,
                                  "eps_decay_episodes": 100, **off}  # as trained, before the exploration screen
    assert PRESETS["default-before-screen"] == {"sigma0": 0.5, "eps_end": 0.05, "eps_decay_episodes": 100, **off}
    assert all(study_cells.STUDY_CELLS[c]["sigma0"] == 0.5 for c in study_cells.STUDY_CELLS if "sigma0-" not in c)
    # frozen at the value it was trained with
    assert study_cells.STUDY_CELLS[study_cells.FINALIST]["demo_fraction"] == 0.25
    results = ROOT / "results"
    cells = {name: values for name, values in study.grid(study_cells.STUDY_CELLS, ("low", "middle", "high"),
                                                          ("noisynet", "madqn")).items()
             if (results / "study" / name).is_dir()}
    assert len(cells) > 50
    sweep.plan(cells, range(5), results / "study")  # raises "other settings" on a mismatch
    for preset in PRESETS:  # 3 densities x the preset's learners and seeds (a confirmation's not all trained yet)
        plan = compare.PLANS[preset]
        assert len(compare.comparison(preset, out=ROOT / compare.default_out(preset))) == 3 * len(plan.learners) * \
            len(plan.seeds)


def run_study(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "platoon", "study", "--cells", "paper-scene", "--seeds", "0-1",
                             "--workers", "1", "--out", str(out), *TINY_ARGS, *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,  # its own process group, as a terminal's foreground job
                            preexec_fn=default_sigint)


def test_ctrl_c_then_the_same_command_resumes_to_the_uninterrupted_result(tmp_path):
    """Oracle: an uninterrupted sweep of the same settings; Ctrl-C (SIGINT to the process group) while the second
    run trains; the same command again skips the finished run and resumes the other from its checkpoint."""
    longer = ("--episodes", "40")  # so that the second run is still training when the signal comes, even under load
    whole = run_study(tmp_path / "whole", *longer)
    assert whole.wait(timeout=300) == 0, whole.stderr.read()
    cut = run_study(tmp_path / "cut", *longer)
    first = tmp_path / "cut" / "low-noisynet-paper-scene" / "seed0" / "final_eval.json"
    second = first.parent.parent / "seed1" / "episodes.csv"
    deadline = time.time() + 240
    while not (first.exists() and second.exists() and len(second.read_text().splitlines()) >= 2):
        assert time.time() < deadline and cut.poll() is None, "the sweep ended before it could be interrupted"
        time.sleep(0.05)
    assert cut.poll() is None, "the sweep ended before it could be interrupted"
    os.killpg(cut.pid, signal.SIGINT)  # Ctrl-C: the driver and its worker processes all get SIGINT
    cut.wait(timeout=120)
    assert cut.returncode != 0
    finished = first.read_bytes()
    resumed = run_study(tmp_path / "cut", *longer)
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    assert first.read_bytes() == finished  # the finished run was skipped
    for seed in (0, 1):
        a = tmp_path / "whole" / "low-noisynet-paper-scene" / f"seed{seed}"
        b = tmp_path / "cut" / "low-noisynet-paper-scene" / f"seed{seed}"
        strip = lambda p: [line.rsplit(",", 1)[0] for line in p.read_text().splitlines()]  # noqa: E731 (wall_s)
        assert strip(a / "episodes.csv") == strip(b / "episodes.csv")
        ours, theirs = json.loads((a / "final_eval.json").read_text()), json.loads((b / "final_eval.json").read_text())
        assert same({k: ours[k] for k in study.SUMMARY_METRICS}, {k: theirs[k] for k in study.SUMMARY_METRICS})


def test_study_cli_errors_are_one_line_before_any_work(tmp_path, capsys):
    from test_madqn import one_line_error  # exit 2, one line on stderr, no traceback

    for extra, message in ((["--densities", "rush"], "unknown density"), (["--cells", "nope"], "unknown cell"),
                           (["--set", "lr=-1"], "lr must be > 0"), (["--seeds", "5-1"], "seeds must look like"),
                           (["--workers", "-1"], "--workers takes a number of parallel runs >= 1"),
                           (["--workers", "0"], "--workers takes a number of parallel runs >= 1"),
                           (["--set", "env_config=[1,2]"], "env_config must be a JSON object")):
        assert message in one_line_error(capsys, ["study", "--out", str(tmp_path / "o"), *extra])
    assert not (tmp_path / "o").exists()


def test_summary_medians_and_bootstrap_intervals_by_hand(tmp_path):
    """Hand-made final_eval.json files: the median over seeds, and a CI that contains it."""
    runs = sweep.plan({"a": {}}, [0, 1, 2], tmp_path, TINY)
    rates = [0.1, 0.5, 0.2]
    for run, rate in zip(runs, rates):
        run.folder.mkdir(parents=True)
        values = {m: rate for m in study.SUMMARY_METRICS} | {"train_wall_s": 10.0 * (1 + rates.index(rate))}
        (run.folder / "final_eval.json").write_text(json.dumps(values))
    (row,) = study.summarise(runs)
    assert row["seeds"] == 3 and row["collision_rate"] == pytest.approx(0.2) and row["wall_s"] == 20.0
    low, high = row["collision_rate_ci"]
    assert 0.1 <= low <= 0.2 <= high <= 0.5
    assert "| a | 3 | 0.20 [" in study.format_summary([row])


def test_ray_backend_gives_the_process_backends_results(tmp_path):
    """A real local Ray cluster; oracle: the same sweep on the process backend (runs are deterministic)."""
    ray = pytest.importorskip("ray", reason="Ray is optional: pip install -r requirements-ray.txt")
    runs = {b: sweep.plan({"a": {}}, [0], tmp_path / b, TINY) for b in ("process", "ray")}
    try:
        finals = {b: sweep.sweep(r, workers=1, backend=b, progress=False) for b, r in runs.items()}
    finally:
        ray.shutdown()
    keys = study.SUMMARY_METRICS + ("training_crashes",)
    assert same([{k: f[k] for k in keys} for f in finals["ray"]], [{k: f[k] for k in keys} for f in finals["process"]])
    assert sorted(files(runs["ray"][0].folder)) == sorted(sweep.RUN_FILES)
    assert np.isfinite(finals["ray"][0]["mean_return"])


def test_choice_rule_picks_the_cheapest_cell_meeting_the_target_else_the_nearest():
    """By hand: the target is collision <= 0.10, overtake >= 0.6, cohesion >= 0.5 (medians)."""
    def row(cell, episodes, deviations, collision, overtake, cohesion):
        return dict(cell=cell, episodes=episodes, deviations=deviations, collision_rate=collision,
                    overtake_rate=overtake, cohesion=cohesion)

    rows = [row("long", 1000, 1, 0.0, 0.9, 0.9), row("short", 600, 2, 0.1, 0.6, 0.5),
            row("shorter-but-crashes", 200, 0, 0.3, 0.9, 0.9), row("short-fewer-changes", 600, 1, 0.05, 0.7, 0.6)]
    assert study.choose(rows) == (rows[3], True)
    assert study.shortfalls(rows[2]) == {"collision_rate": pytest.approx(0.2), "overtake_rate": 0.0, "cohesion": 0.0}
    misses = [row("two-misses", 200, 0, 0.3, 0.1, 0.9), row("one-big-miss", 600, 1, 0.05, 0.0, 0.9),
              row("one-small-miss", 600, 2, 0.05, 0.5, 0.9)]
    assert study.choose(misses) == (misses[2], False)
    # a tie in targets met and in shortfall: the cheaper cell, as when the target is met
    ties = [row("long", 600, 3, 0.0, 0.2, 0.7), row("short", 200, 3, 0.0, 0.2, 0.9)]
    assert study.choose(ties) == (ties[1], False)
    with pytest.raises(ValueError, match="no finished cells"):
        study.choose([])


def target_refs(best=150.0, scripted=200.0, two_phase=185.0):
    """A scene's reference platoons by hand: the best constant is FASTER at `best`."""
    refs = {p: {"mean_return": 0.0} for p in evaluation.REFERENCE_POLICIES}
    refs["constant:FASTER"]["mean_return"], refs["scripted"]["mean_return"] = best, scripted
    refs["two-phase"]["mean_return"] = two_phase
    return refs


def evals_of(*rows):
    keys = ("mean_return", "collision_rate", "own_lane_overtake_rate", "cohesion", "train_wall_s")
    return [dict(zip(keys, row)) for row in rows]


def test_learner_target_clauses_by_hand():
    """Medians over seeds, by hand: returns 180, 200, 190 -> 190 = best constant 150 + 40 (the paired differences
    30, 50, 40 are all above 0, so their CI is); 190 / 200 = 0.95; 190 - 185 = +5; the slowest run 800 s."""
    evals = evals_of((180, 0.00, 0.6, 0.5, 700), (200, 0.10, 0.4, 0.7, 800), (190, 0.05, 0.5, 0.6, 600))
    check = study.target_check(evals, target_refs(), "low")
    assert list(check) == list(study.CLAUSES)
    assert check == {"return - best constant": (40.0, True), "collision rate": (0.05, True),
                     "own-lane overtake rate": (0.5, True), "cohesion": (0.6, True),
                     "return / scripted": (0.95, True), "return - two-phase plan": (5.0, True),
                     "slowest run s": (800, True)}
    high = study.target_check(evals, target_refs(), "high")["own-lane overtake rate"]
    assert high == (0.5, True) and study.target_check(evals, target_refs(), "middle")["own-lane overtake rate"] == \
        (0.5, None)  # no bound at middle density
    # each clause missed in turn, just past its bound
    missed = study.target_check(evals_of((180, 0.06, 0.45, 0.49, 901), (181, 0.06, 0.45, 0.49, 10),
                                         (182, 0.06, 0.45, 0.49, 10)), target_refs(151.1, 214.2, 181.0), "low")
    assert [met for _, met in missed.values()] == [False] * len(study.CLAUSES)
    assert missed["return - best constant"][0] == pytest.approx(29.9)
    # +30 on the median but one seed below the constant: the paired CI includes 0
    mixed = study.target_check(evals_of((300, 0, 1, 1, 1), (140, 0, 1, 1, 1), (180, 0, 1, 1, 1)), target_refs(), "low")
    assert mixed["return - best constant"] == (30.0, False)
    one = study.target_check(evals_of((300, 0, 1, 1, 1)), target_refs(), "low")  # one seed: no CI, not met
    assert one["return - best constant"] == (150.0, False)


def test_frontier_ranks_by_clauses_met_then_return_and_formats_each_clause(tmp_path):
    runs = sweep.plan({"a": {}, "b": {}, "c": {}}, [0], tmp_path, TINY)
    values = {"a": (160, 0.0, 0.6, 0.6, 10), "b": (250, 0.5, 0.0, 0.0, 10), "c": (170, 0.0, 0.6, 0.6, 10)}
    for run in runs:
        run.folder.mkdir(parents=True)
        (run.folder / "final_eval.json").write_text(json.dumps(evals_of(values[run.cell])[0]))
    refs = {cell: target_refs() for cell in ("a", "b", "c")}
    checks = study.frontier(runs, refs)
    assert list(checks) == ["c", "a", "b"]  # c meets 5 clauses (170 / 200 = 0.85 of the scripted), a 4, b 3
    table = study.format_target_check(checks).splitlines()
    assert table[0].startswith("| cell | seeds | return - best constant (>= +30, CI > 0) | collision rate (<= 0.05)")
    assert table[2] == "| c | 1 | +20.0 no | 0.00 yes | 0.60 yes | 0.60 yes | 0.85 yes | -15.0 no | 10 yes | 5 of 7 |"
    assert table[3].endswith("| 4 of 7 |") and table[4] == \
        "| b | 1 | +100.0 no | 0.50 no | 0.00 no | 0.00 no | 1.25 yes | +65.0 yes | 10 yes | 3 of 7 |"


def test_pareto_front_by_hand_and_the_frontier_figure_is_drawn(tmp_path):
    """(cohesion, return - best constant): a (0.2, 20) and d (0.9, -10) are beaten by no cell; b (0.1, 10) is beaten
    by a on both, c (0.5, -20) by d; a tie on one axis and worse on the other is beaten too (e (0.9, -30))."""
    point = lambda x, y: (3, {"cohesion": (x, True), "return - best constant": (y, False)})  # noqa: E731
    checks = {"a": point(0.2, 20), "b": point(0.1, 10), "c": point(0.5, -20), "d": point(0.9, -10),
              "e": point(0.9, -30)}
    assert study.pareto(checks) == ["a", "d"]
    from PIL import Image

    refs = target_refs() | {"scripted": {"mean_return": 200.0, "cohesion": 0.75},
                            "two-phase": {"mean_return": 185.0, "cohesion": 0.8}}
    full = {c: (n, {k: check.get(k, (0.0, False)) for k in study.CLAUSES}) for c, (n, check) in checks.items()}
    figures.plot_frontier(full, tmp_path / "f.png", "t", refs)
    pixels = np.asarray(Image.open(tmp_path / "f.png").convert("L"))
    assert pixels.std() > 10  # not blank


def test_budget_reads_the_periodic_evaluations_before_each_budget(tmp_path):
    """Hand-made evals.csv: evaluations every 20 episodes with collision rate = episode / 1000; at budget 40 the
    window (0, 40] holds episodes 20 and 40 -> 0.03; a budget beyond the run is skipped; the median over seeds."""
    import csv

    runs = sweep.plan({"a": {"episodes": 80}}, [0, 1, 2], tmp_path, TINY | {"episodes": 80})
    for k, run in enumerate(runs):
        run.folder.mkdir(parents=True)
        (run.folder / "final_eval.json").write_text("{}")
        with open(run.folder / "evals.csv", "w", newline="") as f:
            w = csv.DictWriter(f, ["episode", *study.SUMMARY_METRICS])
            w.writeheader()
            w.writerows({"episode": e, **{m: e / 1000 + [0, 1, 5][k] for m in study.SUMMARY_METRICS}}
                        for e in range(20, 81, 20))
    rows = study.budget(runs, budgets=(40, 80, 100, 120))  # 100: beyond the 80-episode runs, though 80 is in its window
    assert [(r["budget"], r["seeds"]) for r in rows] == [(40, 3), (80, 3)]
    assert rows[0]["collision_rate"] == pytest.approx(0.03 + 1)  # seeds add 0, 1, 5: the median adds 1 (the mean 2)
    assert rows[1]["cohesion"] == pytest.approx(0.07 + 1)
    assert "| a | 40 | 3 | 1.03 |" in study.format_budget(rows)


# ----- has it learned? ------------------------------------------------------------------------------------------
def ev(*returns, seeds=None) -> dict:
    """An evaluation dict as `evaluate` writes it: per-episode returns on env seeds 200, 201, ... and their mean."""
    return {"seeds": list(seeds or range(200, 200 + len(returns))), "returns": list(returns),
            "mean_return": float(np.mean(returns))}


def test_t_interval_and_welch_match_scipys_t_tests():
    """Oracle: scipy's one-sample and Welch t tests' confidence intervals (stats.ttest_1samp, ttest_ind)."""
    from scipy import stats as scipy_stats

    d = [3.0, -1.0, 4.0, 1.0, 5.0]
    ci = scipy_stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
    assert stats.t_interval(d) == pytest.approx((2.4, ci.low, ci.high))
    x, y = [10.0, 12.0, 9.0, 15.0, 11.0], [8.0, 8.5, 9.0, 7.5, 12.0, 6.0]
    ci = scipy_stats.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
    assert stats.welch_interval(x, y) == pytest.approx((np.mean(x) - np.mean(y), ci.low, ci.high))
    assert np.isnan(stats.t_interval([1.0])[1]) and np.isnan(stats.welch_interval([1.0], [2.0, 3.0])[2])


def coverage(interval, n: int = 5, reps: int = 4000, seed: int = 0) -> float:
    """The share of `reps` samples of n draws from N(1, 2²) whose interval(sample) -> (mean, low, high) holds 1."""
    rng = np.random.default_rng(seed)
    hits = 0
    for sample in rng.normal(1.0, 2.0, size=(reps, n)):
        _, low, high = interval(sample)
        hits += low <= 1.0 <= high
    return hits / reps


def percentile_bootstrap(sample, resamples: int = 2000, seed: int = 0):
    """The 95% percentile bootstrap of the mean (what the learned test used before): numpy, by hand."""
    means = np.random.default_rng(seed).choice(sample, size=(resamples, len(sample))).mean(axis=1)
    return float(np.mean(sample)), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def test_t_interval_covers_95_percent_at_5_seeds_where_the_percentile_bootstrap_does_not():
    """Simulated normal data, n = 5 (the comparison's seeds), 4,000 samples: the Student-t interval holds the true
    mean 0.93-0.97 of the time; the percentile bootstrap (planted in its place) covers about 0.85 and fails."""
    assert 0.93 <= coverage(stats.t_interval) <= 0.97
    assert not 0.93 <= coverage(percentile_bootstrap, reps=1000) <= 0.97


def test_learned_test_pairs_scenes_and_each_seed_with_its_own_start():
    """By hand. Learner seeds with mean returns 10, 11, 12 against untrained 9, 10, 11: every paired difference is
    +1, so the interval is [1, 1] and it has learned, although the two groups' spreads overlap; the same learner
    against untrained 11, 9, 10 (the same values, other pairs: -1, 2, 2, t interval 1 ± 4.3 x 1) has not. Equal to
    the best constant platoon: not learned. One seed: no interval, not learned. Scene by scene: d_k is the mean over
    the episodes of the per-scene differences; evaluations on other scenes are refused."""
    learner = [ev(9.0, 11.0), ev(10.0, 12.0), ev(11.0, 13.0)]
    constant = ev(4.0, 6.0)
    test = learned.learned_test(learner, constant, [ev(8.0, 10.0), ev(9.0, 11.0), ev(10.0, 12.0)])
    assert test["vs_untrained"] == (1.0, 1.0, 1.0) and test["learned"]
    # 5, 6, 7: 6 ± t(0.975, 2) x 1 / √3 = 6 ± 2.48
    assert test["vs_constant"] == pytest.approx((6.0, 6.0 - 2.4841, 6.0 + 2.4841), abs=1e-4)
    assert test["untrained"] == 10.0 and test["constant"] == 5.0
    assert test["start"] == "untrained" and test["pretrained"] is None and test["vs_pretrained"] is None
    shuffled = learned.learned_test(learner, constant, [ev(10.0, 12.0), ev(8.0, 10.0), ev(9.0, 11.0)])
    assert shuffled["vs_untrained"][0] == pytest.approx(1.0) and shuffled["vs_untrained"][1] < 0
    assert not shuffled["learned"]
    assert not learned.learned_test(learner, ev(11.0, 11.0), [ev(0.0, 0.0)] * 3)["learned"]
    single = learned.learned_test([ev(10.0)], ev(0.0), [ev(0.0)])
    assert np.isnan(single["vs_constant"][1]) and not single["learned"]
    with pytest.raises(ValueError, match="one untrained evaluation per learner seed"):
        learned.learned_test(learner[:2], constant, [ev(1.0, 1.0)])
    with pytest.raises(ValueError, match="different scenes"):
        learned.learned_test(learner, ev(4.0, 6.0, seeds=[300, 301]), [ev(0.0, 0.0)] * 3)
    # scene pairing: +3 on scene 200 and -1 on scene 201 is +1; files without per-episode returns pair by means
    assert stats.scene_paired(ev(10.0, 2.0), ev(7.0, 3.0)) == 1.0
    assert stats.scene_paired({"mean_return": 5.0}, {"mean_return": 2.0}) == 3.0
    assert learned.best_constant({"scripted": {"mean_return": 9.0}, "constant:IDLE": {"mean_return": 3.0},
                                "constant:FASTER": {"mean_return": 4.0}}) == "constant:FASTER"
    line = learned.format_learned({"a": test | {"best_constant": "constant:IDLE", "did": "learned"}}).splitlines()[2]
    assert line == "| a | 3 | 11.0 | constant:IDLE (5.0) | 10.0 | n/a | +6.0 [" + \
        line.split("[", 1)[1].split("]")[0] + "] | +1.0 [+1.0, +1.0] (untrained) | yes | learned |"


def test_learned_test_starts_from_the_better_of_untrained_and_pre_trained_and_names_imitation():
    """By hand. Untrained networks return 0, the pre-trained ones 19, 20, 21 (imitation alone): the learner's
    19, 20, 22 beats the untrained ones but not its start, the pre-trained ones, so it has not learned; it is below
    its teacher (scripted, 25) and not above its pre-trained networks: imitated. A learner 5 above every
    pre-trained network has learned; one far below them, above the teacher, has neither learned nor imitated."""
    learner = [ev(19.0), ev(20.0), ev(22.0)]
    untrained, pretrained = [ev(0.0)] * 3, [ev(19.0), ev(20.0), ev(21.0)]
    test = learned.learned_test(learner, ev(-5.0), untrained, pretrained)
    assert test["start"] == "pre-trained" and test["vs_start"] == test["vs_pretrained"]
    assert test["vs_untrained"][1] > 0 and test["vs_pretrained"][0] == pytest.approx(1 / 3) and not test["learned"]
    three = " (3 seeds: an anecdote, a claim needs 5)"
    assert learned.learned_or_imitated(test, teacher=25.0) == "imitated" + three
    assert learned.learned_or_imitated(test, teacher=15.0) == "not learned" + three  # above its teacher
    better = learned.learned_test([ev(24.0), ev(25.0), ev(26.0)], ev(-5.0), untrained, pretrained)
    assert better["learned"] and better["vs_start"] == pytest.approx((5.0, 5.0, 5.0))
    assert learned.learned_or_imitated(better, teacher=30.0) == "learned" + three
    none = learned.learned_test(learner, ev(-5.0), untrained)
    assert none["start"] == "untrained"
    assert learned.learned_or_imitated(none | {"learned": False}, 25.0) == "not learned" + three


def test_a_verdict_on_fewer_than_five_seeds_says_it_is_an_anecdote():
    """A claim about learning rests on at least 5 training seeds: the same passed test (every seed 5 above its
    start and the constant platoon) reads "learned" on 5 seeds and 8, and names itself an anecdote on 2 and 4."""
    for seeds, label in ((2, "learned (2 seeds: an anecdote, a claim needs 5)"),
                         (4, "learned (4 seeds: an anecdote, a claim needs 5)"), (5, "learned"), (8, "learned")):
        test = learned.learned_test([ev(5.0 + k % 2, 6.0) for k in range(seeds)], ev(0.0, 0.0), [ev(0.0, 0.0)] * seeds)
        assert test["learned"], seeds
        assert learned.learned_or_imitated(test, teacher=100.0) == label


def test_one_seed_is_undecided_and_prints_no_interval():
    """With one training seed there is no t interval: the row says so and decides nothing, however large the
    difference (by hand: 20 - (-5) = +25.0)."""
    test = learned.learned_test([ev(20.0)], ev(-5.0), [ev(0.0)], [ev(19.0)])
    assert test["seeds"] == 1 and not test["learned"]
    assert learned.learned_or_imitated(test, teacher=25.0) == "undecided (1 seed)"
    line = learned.format_learned({"a": test | {"best_constant": "constant:IDLE", "did": "x"}}).splitlines()[2]
    assert "+25.0 [1 seed: no interval]" in line and "nan" not in line
    assert stats.format_interval((6.0, 1.0, 11.04)) == "+6.0 [+1.0, +11.0]"


def test_references_are_every_reference_platoon_cached_per_scene(tmp_path):
    """Oracle: evaluate() of each reference policy in the cell's scene. A second call reads the cache (the file is
    not rewritten); a changed scene, or a cache without the scene (the old format), is evaluated again."""
    cells = {"a": {"density": "high", "env_config": {"duration": 3}}}
    refs = learned.references(cells, tmp_path, seeds=(200, 201), workers=1, progress=False)
    assert list(refs["a"]) == list(evaluation.REFERENCE_POLICIES)
    for name in ("constant:LANE_LEFT", "scripted"):
        assert same(refs["a"][name], evaluate(evaluation.reference_policy(name), "high", (200, 201), {"duration": 3}))
    path = tmp_path / "references.json"
    stamp = path.stat().st_mtime_ns
    assert same(learned.references(cells, tmp_path, seeds=(200, 201), workers=1, progress=False), refs)
    assert path.stat().st_mtime_ns == stamp
    other = learned.references({"a": {"density": "high", "env_config": {"duration": 2}}}, tmp_path, seeds=(200, 201),
                             workers=1, progress=False)
    assert not same(other, refs)
    assert same(other["a"]["constant:IDLE"], evaluate(evaluation.reference_policy("constant:IDLE"), "high", (200, 201),
                                                      {"duration": 2}))
    path.write_text(json.dumps({"a": {"scripted": {"mean_return": 0.0}}}))  # the cache before the learned test
    assert same(learned.references(cells, tmp_path, seeds=(200, 201), workers=2, progress=False), refs)


def test_references_evaluate_each_scene_once(tmp_path, monkeypatch):
    """Two cells of one scene, and a third cell of it added later: every policy is played once per scene."""
    played = []
    real = sweep.play_all
    monkeypatch.setattr(learned, "play_all", lambda jobs, *a, **k: played.extend(jobs) or real(jobs, *a, **k))
    scene = {"density": "low", "env_config": {"duration": 2}}
    refs = learned.references({"a": scene, "b": {**scene, "lr": 1.0}}, tmp_path, seeds=(200,), workers=1,
                              progress=False)
    assert len(played) == len(evaluation.REFERENCE_POLICIES) and same(refs["a"], refs["b"])
    again = learned.references({"c": scene}, tmp_path, seeds=(200,), workers=1, progress=False)
    assert len(played) == len(evaluation.REFERENCE_POLICIES) and same(again["c"], refs["a"])
    assert set(json.loads((tmp_path / "references.json").read_text())) == {"a", "b", "c"}


def test_complete_adds_the_untrained_evaluation_and_refreshes_old_final_evals(tmp_path):
    """A finished run as older sweeps left it (no untrained_eval.json, no own-lane metrics, no per-episode records,
    no pre-trained evaluation, no unshielded twin) is brought to what a sweep writes now, the twins aside (they are
    `shields`'); one whose network no longer gives its final_eval.json is refused."""
    runs = sweep.plan({"a": {}}, [0], tmp_path, TINY)
    sweep.sweep(runs, workers=1, progress=False)
    folder = runs[0].folder
    names = ("final_eval.json", "untrained_eval.json", "pretrained_eval.json")
    now = {name: without_twin(json.loads((folder / name).read_text())) for name in names}
    per_episode = ("seeds", "returns", "collisions", "vetoes", "gap_keeping", "mean_vetoes", "mean_gap_keeping")
    old = {k: v for k, v in now["final_eval.json"].items()
           if not k.startswith(("own_lane", "mean_own_lane")) and k not in per_episode}
    (folder / "final_eval.json").write_text(json.dumps(old))
    (folder / "untrained_eval.json").unlink()
    (folder / "pretrained_eval.json").write_text(json.dumps({k: now["pretrained_eval.json"][k]
                                                             for k in ("mean_return", "eval_seeds")}))
    assert sweep.complete(runs, workers=1, progress=False) == 1
    for name in names:
        assert same(json.loads((folder / name).read_text()), now[name]), name
    assert sweep.complete(runs, workers=1, progress=False) == 0  # nothing left to do
    (folder / "final_eval.json").write_text(json.dumps(old | {"mean_return": old["mean_return"] + 1}))
    with pytest.raises(RuntimeError, match="no longer gives its final_eval.json .*mean_return"):
        sweep.complete(runs, workers=1, progress=False)


class Crash(Exception):
    """Stands for a crash or a Ctrl-C (pytest itself stops on a KeyboardInterrupt)."""


def _crash_after(monkeypatch, n: int) -> list:
    """sweep._play that plays `n` jobs and then raises, as a crash or Ctrl-C would stop it -> the jobs played."""
    monkeypatch.undo()  # the real _play, not an earlier stand-in
    played, real = [], sweep._play

    def play(job):
        if len(played) == n:
            raise Crash
        played.append(job)
        return real(job)
    monkeypatch.setattr(sweep, "_play", play)
    return played


def test_evaluations_are_saved_as_they_finish_and_a_crash_loses_none_of_them(tmp_path, monkeypatch):
    """references and complete write each evaluation as it finishes: after a crash on the third job the first two
    are on disk, and the next call plays only the jobs that were not finished."""
    scene = {"density": "low", "env_config": {"duration": 2}}
    played = _crash_after(monkeypatch, 2)
    with pytest.raises(Crash):
        learned.references({"a": scene}, tmp_path, seeds=(200,), workers=1, progress=False)
    cached = json.loads((tmp_path / "references.json").read_text())["a"]["policies"]
    assert sorted(cached) == sorted(job.policy for job in played) and len(cached) == 2
    played = _crash_after(monkeypatch, 99)
    refs = learned.references({"a": scene}, tmp_path, seeds=(200,), workers=1, progress=False)
    policies = evaluation.REFERENCE_POLICIES
    assert len(played) == len(policies) - 2 and set(refs["a"]) == set(policies)

    monkeypatch.undo()  # the sweep trains for real
    runs = sweep.plan({"b": {}}, [0], tmp_path / "runs", TINY)
    sweep.sweep(runs, workers=1, progress=False)
    strip_twins(runs[0])  # a run trained before runs evaluated themselves unshielded
    played = _crash_after(monkeypatch, 2)  # three jobs: the unshielded twin of each file
    with pytest.raises(Crash):
        sweep.complete(runs, workers=1, progress=False, shields=True)
    twins = [name for name in ("final_eval.json", "untrained_eval.json", "pretrained_eval.json")
             if "unshielded" in json.loads((runs[0].folder / name).read_text())]
    assert len(twins) == 2
    played = _crash_after(monkeypatch, 99)
    assert sweep.complete(runs, workers=1, progress=False, shields=True) == 1 and len(played) == 1


def test_complete_with_shields_adds_the_unshielded_twin_of_every_evaluation(tmp_path):
    """The default scene has both safety layers on: `shields` adds, to each evaluation file, the same networks on
    the same env seeds with both off; oracle: `evaluate` in the scene with safety_supervisor and av_gap_keeping
    False. A scene with neither layer (the paper's) gets none."""
    runs = sweep.plan({"a": {}, "paper": {"env_config": {}}}, [0], tmp_path, TINY)  # each + duration 4
    assert runs[0].config.env_config["safety_supervisor"] and runs[1].config.env_config == {"duration": 4}
    sweep.sweep(runs, workers=1, progress=False)
    trained = {name: json.loads((runs[0].folder / name).read_text())["unshielded"]  # each run evaluates its own
               for name in ("final_eval.json", "untrained_eval.json", "pretrained_eval.json")}
    strip_twins(runs[0])  # as a run trained before that
    assert sweep.complete(runs, workers=1, progress=False, shields=True) == 1
    final = sweep.final_eval(runs[0])
    assert all(same(json.loads((runs[0].folder / name).read_text())["unshielded"], twin)
               for name, twin in trained.items())  # a run's own twins are complete's
    off = {**runs[0].config.env_config, "safety_supervisor": False, "av_gap_keeping": False}
    expect = evaluate(greedy_policy(load_network(runs[0].folder / "network.pt")[0]), "low", final["eval_seeds"], off)
    assert same(final["unshielded"], expect) and final["unshielded"]["mean_gap_keeping"] == 0
    assert final["unshielded"]["mean_vetoes"] == 0 and "unshielded" in sweep.untrained_eval(runs[0])
    assert "unshielded" in sweep.pretrained_eval(runs[0]) and "unshielded" not in sweep.final_eval(runs[1])
    assert sweep.complete(runs, workers=1, progress=False, shields=True) == 0
    assert scenes.unshielded({"duration": 4}) is None and scenes.unshielded({"av_gap_keeping": True}) == \
        {"av_gap_keeping": False, "safety_supervisor": False}


def test_a_selection_prints_its_summary_without_rewriting_summary_md(tmp_path):
    """`study --cells X --report` must not replace the whole study's summary.md with X's rows."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.md").write_text("the whole study\n")
    proc = subprocess.run([sys.executable, "-m", "platoon", "study", "--cells", "paper-scene", "--seeds", "0", "--out",
                           str(out), "--report", *TINY_ARGS], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "is written only for the whole of it" in proc.stdout
    assert (out / "summary.md").read_text() == "the whole study\n"


def test_the_whole_study_is_every_cell_at_low_density_and_elsewhere_where_it_has_runs(tmp_path):
    """summary.md covers the high-density finalists: a cell appears at another density once its folder exists."""
    cells = {"a": {}, "b": {"algo": "madqn"}}
    (tmp_path / "high-noisynet-a").mkdir()
    (tmp_path / "middle-madqn-b").mkdir()
    (tmp_path / "high-madqn-a").mkdir()  # an algo outside the study's: left out
    assert sorted(study.whole_study(cells, tmp_path)) == ["high-noisynet-a", "low-madqn-b", "low-noisynet-a",
                                                          "middle-madqn-b"]
    assert study.whole_study(cells, tmp_path)["high-noisynet-a"] == {"density": "high", "algo": "noisynet"}
    assert sorted(study.whole_study(cells, tmp_path / "none")) == ["low-madqn-b", "low-noisynet-a"]


def test_the_report_reads_every_seed_on_disk_unless_told_which(tmp_path):
    """`study --report` without --seeds summarises every finished seed (the finalists' 5, the screen's 3); a sweep
    without --seeds trains the default seeds 0-2."""
    (tmp_path / "low-noisynet-a" / "seed4").mkdir(parents=True)
    (tmp_path / "low-noisynet-a" / "seed1").mkdir()
    (tmp_path / "high-noisynet-a" / "seed7").mkdir(parents=True)  # a cell outside the grid: not counted
    (tmp_path / "low-noisynet-a" / "seedling").mkdir()
    assert study.seeds_on_disk({"low-noisynet-a": {}, "low-noisynet-b": {}}, tmp_path) == [1, 4]
    assert study.seeds_on_disk({"low-noisynet-b": {}}, tmp_path) == []
    out = tmp_path / "o"
    command = [sys.executable, "-m", "platoon", "study", "--cells", "paper-scene", "--out", str(out), "--workers", "1"]
    trained = subprocess.run(command + ["--seeds", "3", *TINY_ARGS], cwd=ROOT, capture_output=True, text=True,
                             timeout=300)
    assert trained.returncode == 0, trained.stderr
    proc = subprocess.run(command + ["--report", *TINY_ARGS], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert any(line.startswith("| low-noisynet-paper-scene | 1 |") for line in proc.stdout.splitlines())  # seed 3's run
    assert sorted(p.name for p in (out / "low-noisynet-paper-scene").iterdir()) == ["seed3"]  # nothing else trained


def test_the_whole_study_of_the_sb3_learner_on_a_folder_without_runs_writes_nothing(tmp_path):
    """Without --cells, `--learner sb3-dqn` means the reference-learner cell alone (its report, on a copy of the
    committed runs: tests/test_bad_inputs.py); on a folder without its runs the report says so and writes nothing."""
    pytest.importorskip("stable_baselines3", reason="optional: pip install -r requirements-sb3.txt")
    out = tmp_path / "o"
    out.mkdir()
    proc = subprocess.run([sys.executable, "-m", "platoon", "study", "--learner", "sb3-dqn", "--seeds", "0", "--out",
                           str(out), "--report", *TINY_ARGS], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "no finished runs" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert list(out.iterdir()) == []


def test_sb3_dqn_learner_writes_a_run_in_the_study_layout(tmp_path):
    """A real tiny SB3 DQN run (like the Ray backend's test). Oracles: evaluate() of the saved model reloaded, and of
    a fresh model built with the same seed for the untrained evaluation; the same run again gives the same result."""
    pytest.importorskip("stable_baselines3", reason="optional: pip install -r requirements-sb3.txt")
    from stable_baselines3 import DQN

    from platoon import evaluation, learned, sb3_learner, sweep

    tiny = {**TINY, "algo": "madqn", "episodes": 3}
    runs = sweep.plan({"a": {}}, [0], tmp_path / "one", tiny, learner="sb3-dqn")
    (final,) = sweep.sweep(runs, workers=1, progress=False)
    folder = runs[0].folder
    assert {p.name for p in folder.iterdir()} == {"config.json", "episodes.csv", "final_eval.json",
                                                   "untrained_eval.json", "sb3_model.zip"}
    model = DQN.load(folder / "sb3_model.zip", device="cpu")
    config = runs[0].config
    again = evaluate(sb3_learner.policy_of(model), config.density, evaluation.HELD_OUT_SEEDS, config.env_config)
    assert same({k: final[k] for k in again}, again) and final["learner"] == "sb3-dqn"
    fresh, _ = sb3_learner.build(config)
    start = evaluate(sb3_learner.policy_of(fresh), config.density, evaluation.HELD_OUT_SEEDS, config.env_config)
    assert same({k: sweep.untrained_eval(runs[0])[k] for k in start}, start)
    rows = (folder / "episodes.csv").read_text().splitlines()
    assert rows[0] == "episode,return,steps,wall_s" and len(rows) >= 4  # at least the budget's 3 full episodes
    twin = sweep.plan({"a": {}}, [0], tmp_path / "two", tiny, learner="sb3-dqn")
    assert same({k: v for k, v in sweep.sweep(twin, workers=1, progress=False)[0].items() if "wall" not in k},
                {k: v for k, v in final.items() if "wall" not in k})
    (row,) = [learned.learned_row(runs, {p: {"mean_return": 0.0} for p in evaluation.REFERENCE_POLICIES})]
    assert row["seeds"] == 1
    with pytest.raises(ValueError, match="sb3-dqn learner is ε-greedy DQN"):
        sweep.plan({"a": {}}, [0], tmp_path / "x", TINY, learner="sb3-dqn")  # algo noisynet
    with pytest.raises(ValueError, match="unknown learner"):
        sweep.plan({"a": {}}, [0], tmp_path / "x", tiny, learner="ppo")
    assert not (tmp_path / "x").exists()


def _screen_files(root: Path, returns: dict) -> None:
    """final_eval.json files of a screen: {(folder, ...): [return per seed]} under `root`."""
    for parts, values in returns.items():
        for k, r in enumerate(values):
            (root.joinpath(*parts) / f"seed{k}").mkdir(parents=True, exist_ok=True)
            (root.joinpath(*parts) / f"seed{k}" / "final_eval.json").write_text(json.dumps({"mean_return": r}))


def test_exploration_choice_rule_by_hand(tmp_path, monkeypatch):
    compare_out, out = tmp_path / "compare", tmp_path / "exploration"
    monkeypatch.setattr(exploration, "SCREEN_SETTINGS", {"default": ("default", str(compare_out))})
    compare_out.mkdir()
    (compare_out / "references.json").write_text(json.dumps({  # best constant: 20 at low, 5 at high
        "low": {"policies": {"constant:IDLE": {"mean_return": 10.0}, "constant:FASTER": {"mean_return": 20.0},
                             "scripted": {"mean_return": 99.0}}},
        "high": {"policies": {"constant:IDLE": {"mean_return": 5.0}, "scripted": {"mean_return": 99.0}}}}))
    _screen_files(compare_out, {("low", "noisynet"): [30, 32], ("high", "noisynet"): [15, 15],      # current: 10.5
                                ("low", "madqn"): [20, 20], ("high", "madqn"): [5, 5]})             # current: 0
    _screen_files(out / "default", {
        ("low", "noisynet", "sigma0-0.25"): [40, 40], ("high", "noisynet", "sigma0-0.25"): [5, 6],   # (20 + 0.5) / 2
        ("low", "noisynet", "sigma0-0.1"): [22, 24], ("high", "noisynet", "sigma0-0.1"): [6, 6],     # (3 + 1) / 2
        ("low", "madqn", "eps-0.01-100"): [21, 19], ("high", "madqn", "eps-0.01-100"): [5, 5],       # 0: a tie
        ("low", "madqn", "eps-0.1-100"): [18, 20], ("high", "madqn", "eps-0.1-100"): [4, 4]})        # -1
    choice = exploration.choose_exploration(out, seeds=range(2))
    assert choice["default", "noisynet"]["scores"] == {"sigma0-0.1": 2.0, "sigma0-0.25": 10.25, "sigma0-0.5": 10.5}
    assert choice["default", "noisynet"]["chosen"] == "sigma0-0.5" and choice["default", "noisynet"]["edge"] == "more"
    assert choice["default", "madqn"]["scores"] == {"eps-0.01-100": 0.0, "eps-0.05-100": 0.0, "eps-0.1-100": -1.0}
    assert choice["default", "madqn"]["chosen"] == "eps-0.05-100" and choice["default", "madqn"]["edge"] is None
    grown = exploration.extended_exploration(choice)["default"]  # an edge choice grows both grids on that side
    assert list(grown["noisynet"]) == ["sigma0-0.1", "sigma0-0.25", "sigma0-0.5", "sigma0-1"]
    assert list(grown["madqn"]) == ["eps-0.01-100", "eps-0.05-100", "eps-0.1-100", "eps-0.2-100"]
    (out / "default" / "high" / "madqn" / "eps-0.1-100" / "seed1" / "final_eval.json").unlink()
    choice = exploration.choose_exploration(out, seeds=range(2))
    assert choice["default", "madqn"]["scores"]["eps-0.1-100"] is None and choice["default", "madqn"]["chosen"] is None
    assert "not run yet" in exploration.format_exploration(choice)
    rows = exploration.format_exploration(choice).splitlines()
    assert rows[2].endswith("| sigma0-0.5 | more | sigma0-0.5, at the more edge: the grids grow |")
    assert rows[3].endswith("| not yet | no | not yet |")


@pytest.mark.parametrize("option", [["--densities", "low"], ["--algos", "madqn"], ["--episodes", "10"],
                                    ["--set", "lr=0.01"]])
def test_explore_refuses_options_that_would_change_its_fixed_grid(tmp_path, capsys, option):
    from platoon.cli_screens import main_explore

    with pytest.raises(SystemExit) as err:
        main_explore([*option, "--report", "--out", str(tmp_path / "out"), "--figures", str(tmp_path / "f")])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert f"{option[0]}: the screen's grid is fixed" in message and "--seeds" in message and message.count("\n") == 1
    assert not (tmp_path / "out").exists() and not (tmp_path / "f").exists()


def test_each_setting_explores_as_its_screen_chose(monkeypatch):
    """Oracle: the committed screen, read by the choice rule (`exploration.screen`). Where a setting's choice is made,
    the chosen values are that setting's defaults (`PRESETS["paper"]`; `TrainConfig` for the default setting); where
    it is not made yet, the setting explores as it did before the screen. The default's choice was made again by
    the safety screen (`test_safety_screen` checks `TrainConfig` against it): this screen's is its record's preset."""
    monkeypatch.chdir(ROOT)  # the screen's folders are named from the repo's root
    chosen_again = {"default": "default-before-shield"}
    choice, _, _ = exploration.screen()
    grids = {a: {**algo_grid, **{n: f for side in exploration.EXTENSION.values() for b, (n, f) in side.items()
                                 if b == a}}
             for a, algo_grid in exploration.EXPLORATION.items()}
    assert set(choice) == {(s, a) for s in exploration.SCREEN_SETTINGS for a in grids}
    for (setting, algo), c in choice.items():
        config = TrainConfig.from_dict(settings.merge(PRESETS[chosen_again.get(setting, setting)], {"algo": algo}))
        want = grids[algo][c["chosen"] or exploration.CURRENT[algo]]
        assert {k: getattr(config, k) for k in want} == want, (setting, algo, c["chosen"])


def test_the_screen_runs_in_the_settings_before_it_whatever_the_presets_are_now(monkeypatch):
    """By hand: a paper-literal screen cell is the paper's scene without demonstrations, 200 episodes, with the
    exploration before the screen except the value screened; a preset changed by the screen's choice (here σ0 of
    "paper") leaves the screen's runs as they were trained."""
    from platoon.scenes import PAPER_ENV_CONFIG

    monkeypatch.setitem(settings.PRESETS, "paper", {**settings.PRESETS["paper"], "sigma0": 0.25, "eps_end": 0.1})
    cells = exploration.exploration_cells()
    assert cells["paper/low/madqn/eps-0.01-100"] == {
        "episodes": 200, "demo_episodes": 0, "env_config": PAPER_ENV_CONFIG, "sigma0": 0.5, "eps_end": 0.01,
        "eps_decay_episodes": 100, "density": "low", "algo": "madqn", **settings.NO_TEACHING}
    assert cells["paper/high/noisynet/sigma0-0.1"]["sigma0"] == 0.1
    assert cells["paper/high/noisynet/sigma0-0.1"]["eps_end"] == 0.05
    assert len(cells) == 2 * 2 * 2 * 2  # settings x densities x algos x the values other than the current one


def test_the_screen_grows_the_grids_of_an_edge_choice_and_reports_every_seed(tmp_path, monkeypatch):
    compare_out, out = tmp_path / "compare", tmp_path / "exploration"
    monkeypatch.setattr(exploration, "SCREEN_SETTINGS", {"default": ("default", str(compare_out))})
    compare_out.mkdir()
    (compare_out / "references.json").write_text(json.dumps({  # best constant: 0 at both densities
        "low": {"policies": {"constant:IDLE": {"mean_return": 0.0}}},
        "high": {"policies": {"constant:IDLE": {"mean_return": 0.0}}}}))
    _screen_files(compare_out, {("low", "noisynet"): [1, 3], ("high", "noisynet"): [1, 1],
                                ("low", "madqn"): [1, 1], ("high", "madqn"): [1, 1]})
    _screen_files(out / "default", {  # NoisyNet's least noise wins: an edge, so both grids grow on the "less" side
        ("low", "noisynet", "sigma0-0.1"): [9, 11], ("high", "noisynet", "sigma0-0.1"): [9, 9],
        ("low", "noisynet", "sigma0-0.25"): [2, 2], ("high", "noisynet", "sigma0-0.25"): [2, 2],
        **{(d, "madqn", v): [0, 0] for d in ("low", "high") for v in ("eps-0.01-100", "eps-0.1-100")}})
    choice, diffs, to_train = exploration.screen(out, seeds=range(2))
    assert sorted(to_train) == ["default/high/madqn/eps-0.005-100", "default/high/noisynet/sigma0-0.05",
                                "default/low/madqn/eps-0.005-100", "default/low/noisynet/sigma0-0.05"]
    assert to_train["default/low/noisynet/sigma0-0.05"]["sigma0"] == 0.05
    assert to_train["default/low/madqn/eps-0.005-100"]["eps_end"] == 0.005
    assert choice["default", "noisynet"]["chosen"] is None  # the grown value is not run yet
    assert choice["default", "noisynet"]["first_grid"] == {"chosen": "sigma0-0.1", "edge": "less"}
    assert choice["default", "madqn"]["first_grid"] == {"chosen": "eps-0.05-100", "edge": None}
    rows = exploration.format_exploration(choice).splitlines()
    assert rows[2].startswith("| default | noisynet |") and rows[2].endswith(
        "| not yet | no | sigma0-0.1, at the less edge: the grids grew |")
    assert rows[3].endswith("| eps-0.05-100: the other algorithm's grew them |")
    unmade = {("default", "madqn"): {"scores": {"eps-0.01-100": None}, "chosen": None, "edge": None,
                                     "first_grid": {"chosen": None, "edge": None}}}  # its first grid not all run
    assert exploration.format_exploration(unmade).splitlines()[2].endswith(
        "| not yet | no | not yet: the other algorithm's grew them |")
    assert diffs["default", "low", "noisynet", "sigma0-0.05"] == {}
    _screen_files(out / "default", {(d, "noisynet", "sigma0-0.05"): [4, 4] for d in ("low", "high")} |
                  {(d, "madqn", "eps-0.005-100"): [7, 7] for d in ("low", "high")})
    choice, diffs, _ = exploration.screen(out, seeds=range(2))
    assert choice["default", "noisynet"]["chosen"] == "sigma0-0.1"  # 9.5 against 4 one step further
    assert [k[3] for k in diffs if k[1:3] == ("low", "noisynet")] == [  # from less noise to more, for the figure
        "sigma0-0.05", "sigma0-0.1", "sigma0-0.25", "sigma0-0.5"]
    assert [k[3] for k in diffs if k[1:3] == ("high", "madqn")] == ["eps-0.005-100", "eps-0.01-100", "eps-0.05-100",
                                                                     "eps-0.1-100"]
    assert choice["default", "madqn"]["chosen"] == "eps-0.005-100" and choice["default", "madqn"]["edge"] == "less"
    summary = exploration.format_screen(choice, diffs)
    import matplotlib.pyplot as plt
    from scipy import stats

    mean, sd, n = 10.0, np.sqrt(2), 2  # seeds 9 and 11
    half = stats.t.ppf(0.975, n - 1) * sd / np.sqrt(n)
    assert f"| default | low | noisynet | sigma0-0.1 | 2 | 0: +9.0, 1: +11.0 | +{mean:.1f} [{mean - half:+.1f}, " \
           f"{mean + half:+.1f}] |" in summary
    from platoon.cli_screens import main_explore

    assert main_explore(["--report", "--seeds", "0-1", "--out", str(out), "--figures", str(tmp_path / "f")]) == 0
    assert (out / "summary.md").read_text() == summary + "\n"
    image = plt.imread(tmp_path / "f" / "exploration.png")
    assert image.std() > 0.05  # not blank


def test_the_exploration_screen_trains_only_the_values_that_are_not_the_comparisons():
    cells = exploration.exploration_cells()
    assert len(cells) == 2 * 2 * 2 * 2  # settings x densities x algos x the two new values
    assert cells["paper/high/noisynet/sigma0-0.1"]["sigma0"] == 0.1
    assert cells["paper/high/noisynet/sigma0-0.1"]["demo_episodes"] == 0
    assert cells["default/low/madqn/eps-0.01-100"]["eps_end"] == 0.01
    assert not any(name.endswith(("sigma0-0.5", "eps-0.05-100")) for name in cells)
