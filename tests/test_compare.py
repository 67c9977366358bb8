"""Step 7: the comparison's cells, its statistics against hand computation, its report, its CLI."""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from platoon import compare, evaluation, figures, learned, scenes, stats, sweep, tables
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.settings import PRESETS

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(demo_episodes=20, demo_pretrain_steps=2,
            episodes=5, warmup_steps=5, batch_size=8, eval_every=1, checkpoint_every=1, env_config={"duration": 4})
TINY_ARGS = ["--episodes", str(TINY["episodes"]), "--set",  # TINY, spelled as the CLI takes it
             *(f"{key}={json.dumps(value)}" for key, value in TINY.items() if key != "episodes")]


def default_sigint() -> None:
    """In the child, before exec: SIGINT's default action, which a terminal's foreground job has even when this
    test session was started in the background (where the shell ignores SIGINT for it and its children)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_cells_are_density_and_algo_on_the_preset(tmp_path):
    runs = compare.comparison("default", ("low", "high"), ("noisynet", "madqn"), [0, 1], tmp_path)
    assert [(r.cell, r.seed) for r in runs[:3]] == [("low/noisynet", 0), ("low/noisynet", 1), ("low/madqn", 0)]
    assert runs[0].folder == tmp_path / "low" / "noisynet" / "seed0"
    assert runs[0].config.env_config == DEFAULT_ENV_CONFIG and runs[0].config.episodes == 200
    paper = compare.comparison("paper", ("middle",), ("madqn",), [3], tmp_path / "p")
    assert paper[0].config.env_config == PRESETS["paper"]["env_config"] and paper[0].config.density == "middle"
    assert compare.default_out("default") == Path("results/compare")
    assert compare.default_figures("default-before-shield") == Path("figures/default-before-shield")
    assert compare.default_out("paper") == Path("results/compare-paper")


def test_a_confirmation_plans_fresh_seeds_and_scenes_and_its_record_keeps_the_earlier_ones(tmp_path):
    """By hand: the paper-literal comparison (confirmed) trains seeds 5-12 held out on scenes 300-349; its record
    (paper-before-screen) is seeds 0-4 on scenes 200-219, in the same scene with the exploration before the screen
    (σ0 0.5; ε 1 -> 0.05 over 100 episodes). The default, confirmed after the safety screen, trains seeds 13-20 on
    scenes 400-449; its confirmation before that screen (default-before-shield) keeps seeds 5-12 on 300-349 with the
    layers correcting and nothing teaching. Given seeds and scenes win."""
    assert set(compare.PLANS) == set(PRESETS)
    paper = compare.comparison("paper", ("low",), ("noisynet",), out=tmp_path / "p")
    assert [r.seed for r in paper] == list(range(5, 13)) and paper[0].scenes == tuple(range(300, 350))
    record = compare.comparison("paper-before-screen", ("low",), ("madqn",), out=tmp_path / "r")
    assert [r.seed for r in record] == [0, 1, 2, 3, 4] and record[0].scenes == tuple(range(200, 220))
    c = record[0].config
    assert (c.sigma0, c.eps_start, c.eps_end, c.eps_decay_episodes) == (0.5, 1.0, 0.05, 100)
    assert (c.env_config, c.demo_episodes, c.episodes) == (paper[0].config.env_config, 0, 200)
    default_record = compare.comparison("default-before-screen", ("high",), ("noisynet",), out=tmp_path / "d")
    assert [r.seed for r in default_record] == [0, 1, 2, 3, 4] and default_record[0].scenes == tuple(range(200, 220))
    c = default_record[0].config
    assert (c.sigma0, c.eps_end, c.eps_decay_episodes, c.demo_episodes, c.env_config["safety_supervisor"]) == (
        0.5, 0.05, 100, 100, True)
    default = compare.comparison("default", ("low",), ("madqn",), out=tmp_path / "n")
    assert [r.seed for r in default] == list(range(13, 21)) and default[0].scenes == tuple(range(400, 450))
    before = compare.comparison("default-before-shield", ("middle",), ("noisynet",), out=tmp_path / "b")
    assert [r.seed for r in before] == list(range(5, 13)) and before[0].scenes == tuple(range(300, 350))
    c = before[0].config
    assert (c.store_proposed, c.veto_penalty, c.gap_keeping_penalty, c.unshielded_episodes) == (False, 0.0, 0.0, 0)
    assert (c.sigma0, c.eps_end, c.eps_decay_episodes, c.demo_episodes, c.env_config) == (
        0.05, 0.1, 100, 100, DEFAULT_ENV_CONFIG)
    given = compare.comparison("paper", ("low",), ("madqn",), [7], tmp_path / "g", scenes=[400, 401])
    assert [(r.seed, r.scenes) for r in given] == [(7, (400, 401))]
    planned = [tmp_path / p for p in "prdnbg"]
    assert not any(p.exists() for p in planned)  # planning writes nothing


def test_every_setting_but_the_default_spells_out_what_the_screens_choose():
    """A record stays what it ran when training's defaults take a screen's choice: every preset but the default
    names the shield's fields and both algorithms' exploration, so its committed runs still plan and read."""
    chosen = {"store_proposed", "veto_penalty", "gap_keeping_penalty", "unshielded_episodes", "sigma0", "eps_end",
              "eps_decay_episodes"}
    for preset, values in PRESETS.items():
        if preset != "default":
            assert chosen <= set(values), (preset, sorted(chosen - set(values)))


@pytest.mark.parametrize("kwargs, match", [
    ({"preset": "fast"}, "unknown preset"), ({"densities": ("rush",)}, "unknown density"),
    ({"algos": ("ppo",)}, "unknown algo"), ({"algos": ()}, "unknown algo"), ({"seeds": []}, "no seeds"),
    ({"overrides": {"gama": 0.9}}, "unknown TrainConfig key"),
])
def test_comparison_rejects_bad_input_and_writes_nothing(tmp_path, kwargs, match):
    with pytest.raises((KeyError, ValueError), match=match):
        compare.comparison(**{"out": tmp_path / "out", **kwargs})
    assert not (tmp_path / "out").exists()


def test_interval_edges_are_the_papers_40_episode_intervals():
    assert tables.interval_edges(200) == [(1, 40), (41, 80), (81, 120), (121, 160), (161, 200)]
    assert tables.interval_edges(10) == [(1, 2), (3, 4), (5, 6), (7, 8), (9, 10)]
    with pytest.raises(ValueError, match="equal intervals"):
        tables.interval_edges(12)


def test_interval_returns_by_hand(tmp_path):
    """Hand-made logs: training returns 1..10 over 10 episodes -> interval means 1.5, 3.5, ...; evaluations at
    episodes 2, 4, 6, 8, 10 with returns 10, 20, ... -> one per interval."""
    run = compare.comparison("default", ("low",), ("madqn",), [0], tmp_path, {"episodes": 10})[0]
    run.folder.mkdir(parents=True)
    with open(run.folder / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["episode", "return"])
        w.writeheader()
        w.writerows({"episode": e, "return": float(e)} for e in range(1, 11))
    with open(run.folder / "evals.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["episode", "mean_return"])
        w.writeheader()
        w.writerows({"episode": e, "mean_return": 5.0 * e} for e in range(2, 11, 2))
    assert tables.interval_returns(run).tolist() == [1.5, 3.5, 5.5, 7.5, 9.5]
    assert tables.interval_returns(run, "eval").tolist() == [10.0, 20.0, 30.0, 40.0, 50.0]


def test_statistics_by_hand():
    d, lo, hi = stats.welch_interval([1.0, 2.0, 3.0], [0.0, 0.0, 6.0])
    assert d == pytest.approx(0.0) and lo < 0 < hi
    # Welch by hand: variances of the means 1/3 each, se √(2/3), (2/3)² / (2 (1/3)² / 2) = 4 degrees of freedom,
    # t(0.975, 4) = 2.7764
    d, lo, hi = stats.welch_interval([10.0, 11.0, 12.0], [0.0, 1.0, 2.0])
    half = 2.7764 * (2 / 3) ** 0.5
    assert (d, lo, hi) == pytest.approx((10.0, 10.0 - half, 10.0 + half), abs=1e-3)
    s = tables.rliable_scores([1.0, 2.0, 3.0, 10.0], [0.0, 0.0, 5.0, 5.0], reps=200)
    assert s["iqm_x"] == pytest.approx(2.5)  # the middle half of 1, 2, 3, 10
    assert s["iqm_y"] == pytest.approx(2.5)  # the middle half of 0, 0, 5, 5
    # P(X > Y) + P(X = Y) / 2 over the 16 pairs: 1 beats 2 of y, 2 and 3 beat 2 each, 10 beats all 4 -> 10/16
    assert s["poi"] == pytest.approx(10 / 16)
    assert s["poi_ci"][0] <= s["poi"] <= s["poi_ci"][1]
    # the same scores give the same CIs, whatever numpy's global generator did before; its state is left as it was
    np.random.seed(1)
    np.random.random(7)
    before = np.random.get_state()[1].copy()
    again = tables.rliable_scores([1.0, 2.0, 3.0, 10.0], [0.0, 0.0, 5.0, 5.0], reps=200)
    assert again == s and (np.random.get_state()[1] == before).all()


def test_best_run_prefers_own_lane_overtakes_then_full_passes_then_no_collisions_then_return(tmp_path):
    runs = compare.comparison("default", ("low",), ("noisynet",), [0, 1, 2, 3, 4], tmp_path)
    for run, (own, ovt, coll, ret) in zip(runs, [(0.1, 0.5, 0.0, 900.0), (0.1, 0.6, 0.2, 100.0),
                                                 (0.1, 0.6, 0.1, 50.0), (0.1, 0.6, 0.1, 60.0), (0.0, 0.9, 0.0, 999.0)]):
        run.folder.mkdir(parents=True)
        (run.folder / "final_eval.json").write_text(json.dumps({"mean_own_lane_overtakes": own, "overtake_rate": ovt,
                                                                "collision_rate": coll, "mean_return": ret}))
    assert figures.best_run(runs) == runs[3]
    (runs[4].folder / "final_eval.json").write_text(json.dumps({"mean_own_lane_overtakes": 0.2, "overtake_rate": 0.0,
                                                                "collision_rate": 0.5, "mean_return": 0.0}))
    assert figures.best_run(runs) == runs[4]


def test_verdict_table_formats_each_row():
    row = {"density": "low", "score": "s", "pair": ("noisynet", "madqn"), "seeds": (5, 5), "x": 10.0, "y": 5.0,
           "iqm_x": 10.0, "iqm_x_ci": (9.0, 11.0), "iqm_y": 5.0, "iqm_y_ci": (4.0, 6.0), "poi": 0.9,
           "poi_ci": (0.7, 1.0)}
    lines = tables.format_verdicts([row | {"diff": 5.0, "diff_ci": (1.0, 9.0), "verdict": "v", "compares": "c"},
                                     row | {"diff": 5.0, "diff_ci": (1.0, 9.0), "verdict": "v"}]).splitlines()[2:]
    assert "+5.0 [+1.0, +9.0]" in lines[0] and "0.90 [0.70, 1.00]" in lines[0] and lines[0].endswith("| v | c |")
    assert lines[1].endswith("| v | untested |")


def test_verdict_names_the_winner_only_when_the_ci_of_the_difference_excludes_zero(tmp_path):
    """Hand-made runs: NoisyNet's held-out returns 10, 11, 12 against MADQN's 0, 1, 2 (CI of the difference
    inside [8, 12]); the same MADQN against NoisyNet 0, 1, 3 overlaps."""
    def write(runs, returns):
        for run, value in zip(runs, returns):
            run.folder.mkdir(parents=True, exist_ok=True)
            (run.folder / "final_eval.json").write_text(json.dumps({"mean_return": value}))
            with open(run.folder / "episodes.csv", "w", newline="") as f:
                w = csv.DictWriter(f, ["episode", "return"])
                w.writeheader()
                w.writerows({"episode": e, "return": value} for e in range(1, 6))

    for name, noisynet, verdict in (("a", [10.0, 11.0, 12.0], "NoisyNet-MADQN better"),
                                    ("b", [0.0, 1.0, 3.0], "no clear difference"),
                                    ("c", [-12.0, -11.0, -10.0], "MADQN better")):
        runs = compare.comparison("default", ("low",), ("noisynet", "madqn"), [0, 1, 2], tmp_path / name,
                                  {"episodes": 5})
        write(runs[:3], noisynet)
        write(runs[3:], [0.0, 1.0, 2.0])
        rows = tables.verdicts(runs, reps=200)
        assert [r["score"] for r in rows] == ["last-interval training return", "held-out evaluation return"]
        assert {r["verdict"] for r in rows} == {verdict}, name
        assert rows[1]["diff"] == pytest.approx(np.mean(noisynet) - 1.0)
    one = compare.comparison("default", ("low",), ("noisynet", "madqn"), [0], tmp_path / "d", {"episodes": 5})
    write(one[:1], [10.0])
    write(one[1:], [0.0])
    rows = tables.verdicts(one, reps=200)  # one seed each: no interval, so no verdict however large the gap
    assert {r["verdict"] for r in rows} == {"undecided (1 seed)"}
    assert "+10.0 [1 seed: no interval]" in tables.format_verdicts(rows)


def test_metrics_table_shows_the_mean_alone_for_one_seed_and_the_t_interval_for_two(tmp_path):
    """By hand: returns 10 and 14 -> mean 12, t_{1, 0.975} = 12.706, s = 2.828, half-width 12.706 * 2 = 25.4."""
    runs = compare.comparison("default", ("low",), ("noisynet",), [0, 1], tmp_path)
    for run, value in zip(runs, (10.0, 14.0)):
        run.folder.mkdir(parents=True)
        for name in ("final_eval.json", "untrained_eval.json"):
            (run.folder / name).write_text(json.dumps({k: value for k in evaluation.EVAL_METRICS}))
    one = tables.format_metrics(runs[:1], {}).splitlines()[2]
    assert one.startswith("| low | NoisyNet-MADQN | 1 | 10 | 10.00 |") and "nan" not in one
    two = tables.format_metrics(runs, {}).splitlines()[2]
    assert two.startswith("| low | NoisyNet-MADQN | 2 | 12 [-13, 37] | 12.00 [-13.41, 37.41] |"), two


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A real tiny comparison: low density, both algorithms, 2 seeds, 5 episodes of 4 decisions."""
    out = tmp_path_factory.mktemp("compare")
    runs = compare.comparison("default", ("low",), ("noisynet", "madqn"), [0, 1], out / "results", TINY,
                              scenes=evaluation.HELD_OUT_SEEDS)
    sweep.sweep(runs, workers=2, progress=False)
    return runs, out


def test_report_writes_every_table_and_figure_from_the_runs(tiny):
    """Oracle for Table 2: the interval means computed here from each run's episodes.csv."""
    from PIL import Image

    runs, out = tiny
    result = compare.report(runs, out / "figures", reps=200)
    text = "\n\n".join(result["sections"].values())
    names = {p.name for p in (out / "figures").iterdir()}
    assert {"table2.md", "metrics.md", "verdict.md", "eval_curves.png", "metrics.png", "overtaking_low.png",
            "overtaking_low.gif"} <= names
    for name in ("eval_curves.png", "metrics.png", "overtaking_low.png"):
        assert np.asarray(Image.open(out / "figures" / name).convert("L")).std() > 5, name  # not blank
    gif = Image.open(out / "figures" / "overtaking_low.gif")
    assert 2 <= gif.n_frames <= 5  # the reset frame and up to 4 decisions
    for algo in ("noisynet", "madqn"):
        first = []
        for run in (r for r in runs if r.config.algo == algo):
            with open(run.folder / "episodes.csv", newline="") as f:
                first.append(float(next(csv.DictReader(f))["return"]))  # interval 1 = episode 1
        mean = np.mean(first)
        row = next(line for line in text.splitlines() if line.startswith(f"| low | {tables.ALGO_NAMES[algo]} | 2 | "))
        assert row.startswith(f"| low | {tables.ALGO_NAMES[algo]} | 2 | {mean:.0f} [")
        assert row.endswith({"noisynet": "| 52.51 |", "madqn": "| 33.48 |"}[algo])  # the paper's last interval
    last = {}
    for algo in ("noisynet", "madqn"):
        values = []
        for run in (r for r in runs if r.config.algo == algo):
            with open(run.folder / "episodes.csv", newline="") as f:
                values.append(float(list(csv.DictReader(f))[-1]["return"]))  # interval 5 = episode 5
        last[algo] = np.mean(values)
    assert f"| low | {last['noisynet'] / last['madqn']:.2f} | {52.51 / 33.48:.2f} |" in text  # ours, the paper's
    verdict = (out / "figures" / "verdict.md").read_text()
    assert "| low | last-interval training return | 2+2 |" in verdict
    metrics = (out / "figures" / "metrics.md").read_text()
    assert "| low | scripted |" in metrics and "(best constant) |" in metrics
    assert "| low | untrained NoisyNet-MADQN networks | 2 |" in metrics
    assert "| low | NoisyNet-MADQN after pre-training | 2 |" in metrics and "What the safety layers do" in metrics
    assert "What the runs cost" in metrics and "| all | 4 | " in metrics
    # the unshielded rows: each learner's mean over seeds of its final_eval.json's unshielded twin, by hand
    for algo in ("noisynet", "madqn"):
        evals = [json.loads((r.folder / "final_eval.json").read_text()) for r in runs if r.config.algo == algo]
        on, off = (np.mean([e["collision_rate"] for e in evals]), np.mean([e["unshielded"]["mean_return"]
                                                                          for e in evals]))
        row = next(line for line in metrics.splitlines()[metrics.splitlines().index(
            next(x for x in metrics.splitlines() if x.startswith("| density | policy | seeds | return |"))):]
            if line.startswith(f"| low | {tables.ALGO_NAMES[algo]} | 2 |"))
        assert row.split(" | ")[4] == f"{on:.2f}" and row.split(" | ")[7] == f"{off:.0f}", row
    assert "low/unshielded" in json.loads((out / "results" / "references.json").read_text())
    # the learned test per algorithm, against the runs' own untrained networks (untrained_eval.json, by hand)
    refs = json.loads((out / "results" / "references.json").read_text())["low"]["policies"]
    best = max((p for p in refs if p.startswith("constant:")), key=lambda p: refs[p]["mean_return"])
    for algo in ("noisynet", "madqn"):
        group = [r for r in runs if r.config.algo == algo]
        untrained = np.mean([json.loads((r.folder / "untrained_eval.json").read_text())["mean_return"] for r in group])
        assert f"| low / {tables.ALGO_NAMES[algo]} | 2 | " in verdict
        assert f"| {best} ({refs[best]['mean_return']:.1f}) | {untrained:.1f} |" in verdict
    assert verdict.count("two non-learners") + verdict.count("two learners") + verdict.count("and a non-learner") == 2
    # what each part did: the learner with the layers - the same network unshielded, its mean over seeds by hand
    for algo in ("noisynet", "madqn"):
        evals = [json.loads((r.folder / "final_eval.json").read_text()) for r in runs if r.config.algo == algo]
        layers = np.mean([e["mean_return"] - e["unshielded"]["mean_return"] for e in evals])
        row = next(line for line in verdict.splitlines() if line.startswith(f"| low / {tables.ALGO_NAMES[algo]} | 2 | ")
                   and " -> " in line)  # the row of what each part did
        assert row.split(" | ")[8].startswith(f"{layers:+.1f} ["), row
    # the goals: each learner's unshielded collision rate, the mean over seeds of final_eval.json's twin, by hand
    goal_lines = verdict[verdict.index("The goals"):verdict.index("What each part did")].splitlines()
    for algo in ("noisynet", "madqn"):
        evals = [json.loads((r.folder / "final_eval.json").read_text()) for r in runs if r.config.algo == algo]
        row = next(line for line in goal_lines if line.startswith(f"| low / {tables.ALGO_NAMES[algo]} | 2 | "))
        assert row.split(" | ")[2].startswith(f"{np.mean([e['unshielded']['collision_rate'] for e in evals]):.2f}: ")
        assert row.endswith("| the planner has not played these scenes |") or "every goal met" in row, row
    # Table 2's reference row: the best constant platoon on the runs' training env seeds (references_training.json)
    training = json.loads((out / "results" / "references_training.json").read_text())["low"]
    assert training["policy"] == best and sorted(training["returns"]) == ["0", "1"]
    first = np.mean([training["returns"][k][0] for k in ("0", "1")])  # interval 1 = episode 1
    assert f"| low | {best}, the same env seeds | 2 | {first:.0f} [" in text


def test_the_report_puts_the_planner_beside_every_learner(tiny):
    """The planner on 2 of the tiny comparison's 20 scenes, shielded and unshielded (cached as `python -m platoon
    ceiling` caches it): metrics.md and verdict.md both carry its row, with its return and each learner's share of
    the headroom computed here from the cache, references.json and final_eval.json (scene-paired on those 2)."""
    from platoon import ceiling
    from platoon.planner import PlannerBudget

    runs, out = tiny
    env_config, path, seeds = runs[0].config.env_config, out / "ceiling.json", (200, 201)
    budgets = {"on": PlannerBudget(), "off": ceiling.unshielded_budget()}  # unshielded: SLOWER as a third base
    configs = {"on": env_config, "off": scenes.unshielded(env_config)}
    ceiling.play_ceiling([("low", configs[k], budgets[k], seeds) for k in ("on", "off")], path, progress=False)
    compare.report(runs, out / "ceiling", gifs=False, reps=50, progress=False, ceiling=path)
    saved = json.loads(path.read_text())
    on, off = (np.mean([saved[ceiling.scene_key("low", configs[k], budgets[k])][str(s)]["return"] for s in seeds])
               for k in ("on", "off"))
    refs = json.loads((out / "results" / "references.json").read_text())["low"]["policies"]
    best = max((p for p in refs if p.startswith("constant:")), key=lambda p: refs[p]["mean_return"])
    c = np.mean(refs[best]["returns"][:2])  # scenes 200 and 201 are the first two
    shares = []
    for algo in ("noisynet", "madqn"):
        evals = [json.loads((r.folder / "final_eval.json").read_text()) for r in runs if r.config.algo == algo]
        shares.append(f"{tables.ALGO_NAMES[algo]} " + (stats.format_interval(stats.t_interval(
            [(np.mean(e["returns"][:2]) - c) / (on - c) for e in evals]), 2) if on > c else "no headroom"))
    row = (f"| low | 2 of 20 | {on:.1f} | {off:.1f} (2 scenes) | ")
    for name in ("metrics.md", "verdict.md"):
        text = (out / "ceiling" / name).read_text()
        line = next(x for x in text.splitlines() if x.startswith("| low | 2 of 20 |"))
        assert line.startswith(row) and line.endswith(f"| {'; '.join(shares)} |"), (name, line)
        assert f"+{on - c:.1f} ({best})" in line or f"{on - c:+.1f} ({best})" in line
    assert "| low | 0 of 20 |" in (out / "ceiling" / "metrics.md").read_text()  # the budget check: nothing yet


def test_the_report_asks_whether_it_is_the_noise_only_where_the_noise_free_learner_ran(tiny):
    """The tiny comparison plus 2 real tiny runs of the noise-free learner (σ0 = 0): verdict.md gains the section "Is
    it the noise?", whose held-out row is NoisyNet-MADQN - noise-free, the difference of the means over seeds of
    final_eval.json's return, with Welch's t interval (2 + 2 seeds: ν from Welch-Satterthwaite), all by hand; the
    table2 and metrics rows name it; without those runs the section is absent."""
    from scipy import stats as scipy_stats

    runs, out = tiny
    free = compare.comparison("default", ("low",), ("noisefree",), [0, 1], out / "results", TINY, scenes=runs[0].scenes)
    sweep.sweep(free, workers=2, progress=False)
    assert all(json.loads((r.folder / "config.json").read_text())["sigma0"] == 0.0 for r in free)
    compare.report(runs + free, out / "noise", gifs=False, reps=50, progress=False)
    verdict = (out / "noise" / "verdict.md").read_text()
    section = verdict[verdict.index("Is it the noise?"):verdict.index("The ceiling")]
    x, y = ([json.loads((r.folder / "final_eval.json").read_text())["mean_return"] for r in group]
            for group in ([r for r in runs if r.config.algo == "noisynet"], free))
    vx, vy = np.var(x, ddof=1) / 2, np.var(y, ddof=1) / 2
    nu = (vx + vy) ** 2 / (vx ** 2 + vy ** 2)  # Welch-Satterthwaite, 1 degree of freedom per group
    half = scipy_stats.t.ppf(0.975, nu) * np.sqrt(vx + vy)
    diff = np.mean(x) - np.mean(y)
    row = next(line for line in section.splitlines() if line.startswith("| low | held-out evaluation return | 2+2 |"))
    assert f" | {stats.format_interval((diff, diff - half, diff + half))} | " in row, row
    assert "| NoisyNet-MADQN mean (IQM [CI]) | noise-free (σ0 = 0) mean (IQM [CI]) |" in section
    assert "| low | noise-free (σ0 = 0) | 2 |" in (out / "noise" / "table2.md").read_text()
    assert "| low | noise-free (σ0 = 0) | 2 |" in (out / "noise" / "metrics.md").read_text()
    compare.report(runs, out / "no-noise", gifs=False, reps=50, progress=False)
    assert "Is it the noise?" not in (out / "no-noise" / "verdict.md").read_text()


def test_the_metrics_figure_marks_each_learners_untrained_and_pre_trained_networks(tiny, tmp_path, monkeypatch):
    """Oracle: the means over seeds of each run's untrained_eval.json and pretrained_eval.json, read here."""
    import matplotlib.pyplot as plt

    runs, _ = tiny
    drawn = []
    monkeypatch.setattr(plt, "close", drawn.append)  # keep the figure to read its points
    figures.plot_metrics(runs, {}, tmp_path / "metrics.png")
    ax = drawn[0].axes[evaluation.EVAL_METRICS.index("mean_return")]
    points = {c.get_label(): c.get_offsets()[0] for c in ax.collections if not c.get_label().startswith("_")}
    for algo in ("noisynet", "madqn"):
        group = [r for r in runs if r.config.algo == algo]
        for label, name in ((f"untrained {tables.ALGO_NAMES[algo]} (mean)", "untrained_eval.json"),
                            (f"{tables.ALGO_NAMES[algo]} after pre-training (mean)", "pretrained_eval.json")):
            expected = np.mean([json.loads((r.folder / name).read_text())["mean_return"] for r in group])
            assert points[label][1] == pytest.approx(expected), label


def test_a_report_drawn_mid_sweep_says_how_many_runs_it_reads(tiny):
    """The tiny comparison's 4 finished runs and 2 planned at high density, not trained: the report reads the 4
    and says so in verdict.md and in the summary; the whole comparison's report has no such line."""
    runs, out = tiny
    todo = compare.comparison("default", ("high",), ("noisynet", "madqn"), [0], out / "results", TINY,
                              scenes=runs[0].scenes)
    partial = compare.report(runs + todo, out / "partial", gifs=False, reps=50, progress=False)
    verdict = (out / "partial" / "verdict.md").read_text()
    assert verdict.startswith("Runs finished: 4 of 6; ") and "| high" not in verdict
    assert "Runs finished: 4 of 6; " in compare.summary(partial, out / "partial")
    assert "| high |" not in (out / "partial" / "table2.md").read_text()
    whole = compare.report(runs, out / "whole", gifs=False, reps=50, progress=False)
    assert "Runs finished" not in (out / "whole" / "verdict.md").read_text() + compare.summary(whole, out / "whole")


def test_the_summary_puts_a_densitys_held_out_comparisons_on_one_line():
    """Three learners make two comparisons a density: the summary keeps them on one line, so the main job's
    summary stays short (one line a cell, one a density); the training-return rows stay out of it."""
    def row(density, pair, score, diff, verdict):
        return {"density": density, "pair": pair, "score": score, "diff": diff, "diff_ci": (diff - 1, diff + 1),
                "verdict": verdict}
    held = "held-out evaluation return"
    verdicts = [row("high", ("noisynet", "madqn"), held, 13.2, "NoisyNet-MADQN better"),
                row("high", ("noisynet", "madqn"), "last-interval training return", 4.9, "no clear difference"),
                row("high", ("noisynet", "noisefree"), held, 2.2, "no clear difference")]
    text = compare.summary({"progress": "", "tests": {}, "verdicts": verdicts}, "figures")
    assert text.splitlines()[1] == ("  high, held out: NoisyNet-MADQN - MADQN +13.2 [+12.2, +14.2]: NoisyNet-MADQN "
                                    "better; NoisyNet-MADQN - noise-free (σ0 = 0) +2.2 [+1.2, +3.2]: no clear "
                                    "difference")
    assert len(text.splitlines()) == 3


def test_report_refuses_without_finished_runs(tmp_path):
    runs = compare.comparison("default", ("low",), ("madqn",), [0], tmp_path / "r", TINY)
    with pytest.raises(ValueError, match="no finished runs"):
        compare.report(runs, tmp_path / "f")


def compare_cli(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "platoon", "compare", "--densities", "low", "--algos", "madqn",
                             "--seeds", "0-1", "--scenes", "200-203", "--workers", "1", "--out", str(out / "results"),
                             "--figures", str(out / "figures"), "--no-gif", *TINY_ARGS, *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,  # its own process group, as a terminal's foreground job
                            preexec_fn=default_sigint)


def test_compare_ctrl_c_then_the_same_command_resumes_to_the_uninterrupted_result(tmp_path):
    """Oracle: an uninterrupted comparison; Ctrl-C (SIGINT to the process group) while the second run trains; the
    same command again finishes it, with the same held-out results and the same Table 2."""
    longer = ("--episodes", "40")  # so that the second run is still training when the signal comes, even under load
    whole = compare_cli(tmp_path / "whole", *longer)
    assert whole.wait(timeout=300) == 0, whole.stderr.read()
    cut = compare_cli(tmp_path / "cut", *longer)
    second = tmp_path / "cut" / "results" / "low" / "madqn" / "seed1" / "episodes.csv"
    deadline = time.time() + 240
    while time.time() < deadline and not (second.exists() and len(second.read_text().splitlines()) >= 3):
        time.sleep(0.05)
    assert cut.poll() is None, "the comparison ended before it could be interrupted"
    os.killpg(cut.pid, signal.SIGINT)
    assert cut.wait(timeout=60) != 0
    assert not (second.parent / "final_eval.json").exists()
    resumed = compare_cli(tmp_path / "cut", *longer)
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    for seed in (0, 1):
        a, b = (json.loads((tmp_path / w / "results" / "low" / "madqn" / f"seed{seed}" / "final_eval.json").read_text())
                for w in ("whole", "cut"))
        metrics = evaluation.EVAL_METRICS
        assert json.dumps({k: a[k] for k in metrics}) == json.dumps({k: b[k] for k in metrics})
    assert (tmp_path / "whole" / "figures" / "table2.md").read_text() == \
        (tmp_path / "cut" / "figures" / "table2.md").read_text()


def test_compare_cli_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    from test_madqn import one_line_error  # exit 2, one line on stderr, no traceback

    for extra, message in ((["--densities", "rush"], "unknown density"), (["--preset", "fast"], "invalid choice"),
                           (["--set", "lr=-1"], "lr must be > 0"), (["--report"], "no finished runs"),
                           (["--algos", "ppo"], "unknown algo"), (["--workers", "0"], "parallel runs >= 1"),
                           (["--set", "env_config=[1,2]"], "env_config must be a JSON object")):
        assert message in one_line_error(capsys, ["compare", "--out", str(tmp_path / "o"), "--figures",
                                                  str(tmp_path / "f"), *extra])
    assert not (tmp_path / "o").exists() and not (tmp_path / "f").exists()


def test_target_table_has_one_row_per_density_and_algorithm_with_its_own_references(tmp_path):
    """By hand: low returns 180, 200, 190 against its best constant 150 -> +40; high 100, 120, 110 against 150
    -> -40; each density is read against its own reference platoons."""
    runs = compare.comparison("default", ("low", "high"), ("noisynet",), [0, 1, 2], tmp_path)
    for run in runs:
        run.folder.mkdir(parents=True)
        ret = {"low": 180.0, "high": 100.0}[run.config.density] + [0, 20, 10][run.seed]
        (run.folder / "final_eval.json").write_text(json.dumps({
            "mean_return": ret, "collision_rate": 0.0, "own_lane_overtake_rate": 0.6, "cohesion": 0.6,
            "train_wall_s": 100.0 + run.seed}))
    refs = {d: {p: {"mean_return": 0.0} for p in evaluation.REFERENCE_POLICIES} for d in ("low", "high")}
    for d, scripted in (("low", 200.0), ("high", 120.0)):
        refs[d]["constant:IDLE"]["mean_return"], refs[d]["scripted"]["mean_return"] = 150.0, scripted
    lines = tables.format_target(runs, refs).splitlines()[2:]
    assert lines == ["| low / NoisyNet-MADQN | 3 | +40.0 yes | 0.00 yes | 0.60 yes | 0.60 yes | 0.95 yes | +190.0 yes "
                     "| 102 yes | 7 of 7 |",
                     "| high / NoisyNet-MADQN | 3 | -40.0 no | 0.00 yes | 0.60 yes | 0.60 yes | 0.92 yes | +110.0 yes "
                     "| 102 yes | 6 of 7 |"]


def test_training_reference_returns_are_the_constant_platoon_on_the_training_seeds(tiny):
    """Oracle: play() of the cached policy on each run's training_seeds, in the runs' scene."""
    from platoon.evaluation import play, reference_policy, training_seeds

    runs, out = tiny
    refs = learned.references({"low": {"density": "low", "env_config": runs[0].config.env_config}}, out / "results",
                            workers=1, progress=False)
    training = tables.training_references(runs, refs, out / "results", workers=1, progress=False)["low"]
    for run in runs[:2]:
        rows = play(reference_policy(training["policy"]), "low", training_seeds(run.config.seed, run.config.episodes),
                    run.config.env_config)
        assert training["returns"][str(run.seed)] == [r["return"] for r in rows]


def test_training_references_are_saved_as_they_finish(tiny, monkeypatch):
    """A crash after the first job (the periodic evaluation's seeds) keeps it on disk; the next call plays only the
    training seeds and comes out as one uninterrupted call does."""
    runs, out = tiny
    refs = learned.references({"low": {"density": "low", "env_config": runs[0].config.env_config}}, out / "results",
                            workers=1, progress=False)
    whole = tables.training_references(runs, refs, out / "whole", workers=1, progress=False)
    played, real = [], sweep._play

    def crash_after_one(job):
        if played:
            raise RuntimeError("crash")
        played.append(job)
        return real(job)
    monkeypatch.setattr(sweep, "_play", crash_after_one)
    with pytest.raises(RuntimeError, match="crash"):
        tables.training_references(runs, refs, out / "crash", workers=1, progress=False)
    saved = json.loads((out / "crash" / "references_training.json").read_text())["low"]
    assert saved["eval"] == whole["low"]["eval"] and saved["returns"] == {}
    monkeypatch.setattr(sweep, "_play", lambda job: played.append(job) or real(job))
    assert tables.training_references(runs, refs, out / "crash", workers=1, progress=False) == whole
    assert len(played) == 1 + len(tables.finished(runs)[("low", runs[0].config.algo)])


def test_compares_says_whether_the_verdict_compares_learners():
    tests = {("low", "noisynet"): {"learned": True}, ("low", "madqn"): {"learned": False},
             ("high", "noisynet"): {"learned": False}, ("high", "madqn"): {"learned": False},
             ("middle", "noisynet"): {"learned": True}, ("middle", "madqn"): {"learned": True}}
    assert tables.what_is_compared(tests, "low") == "a learner (NoisyNet-MADQN) and a non-learner"
    assert tables.what_is_compared(tests, "high") == "two non-learners"
    assert tables.what_is_compared(tests, "middle") == "two learners"
    assert tables.what_is_compared({}, "low") == "untested"


def test_table2_reference_row_by_hand(tmp_path):
    """Hand-made logs of 10 episodes and a hand-made training reference: returns e for episode e of seed 0 and 2e
    of seed 1 -> interval 1: means 1.5 and 3 (2.25 over seeds); interval 5 (episodes 9-10): 9.5 and 19 (14.25)."""
    runs = compare.comparison("default", ("low",), ("madqn",), [0, 1], tmp_path, {"episodes": 10})
    for run in runs:
        run.folder.mkdir(parents=True)
        (run.folder / "final_eval.json").write_text("{}")
        with open(run.folder / "episodes.csv", "w", newline="") as f:
            w = csv.DictWriter(f, ["episode", "return"])
            w.writeheader()
            w.writerows({"episode": e, "return": 0.0} for e in range(1, 11))
        (run.folder / "evals.csv").write_text("episode,mean_return\n10,0.0\n")
    ref = {"low": {"policy": "constant:IDLE", "returns": {"0": [float(e) for e in range(1, 11)],
                                                          "1": [2.0 * e for e in range(1, 11)]}, "eval": 7.0}}
    lines = tables.format_table2(runs, "training", ref).splitlines()
    assert lines[3].startswith("| low | constant:IDLE, the same env seeds | 2 | 2 [") and "| 14 [" in lines[3]
    assert tables.format_table2(runs, "eval", ref).splitlines()[3] == \
        "| low | constant:IDLE, the same eval seeds | | 7 | 7 | 7 | 7 | 7 | |"
    # mid-sweep: a density whose reference row is cached but with no finished run yet gets neither row
    ref["high"] = {"policy": "constant:IDLE", "returns": {"5": [1.0] * 10}, "eval": 3.0}
    for source in ("training", "eval"):
        table = tables.format_table2(runs, source, ref)
        assert "| low | constant:IDLE" in table and "| high |" not in table


def test_the_main_job_in_a_clean_clone_leaves_git_status_empty_and_prints_no_error(tmp_path):
    """The README's main job, `python -m platoon compare --report`, run in a fresh clone of the committed tree: it
    rewrites its tables from the committed runs, leaves every committed figure as it is (Fig. 5 is redrawn only
    when what it shows could differ), prints a short summary, and no line that reads as an error."""
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {**os.environ, "PYTHONPATH": str(clone)}
    env.pop("SDL_VIDEODRIVER", None)  # as on a user's machine: make_env sets the headless driver itself
    done = subprocess.run([sys.executable, "-m", "platoon", "compare", "--report"], cwd=clone, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert not [line for line in (done.stdout + done.stderr).splitlines() if "error" in line.lower()]
    assert len(done.stdout.strip().splitlines()) <= 15 and "figures/" in done.stdout
    status = subprocess.run(["git", "status", "--porcelain"], cwd=clone, capture_output=True, text=True, check=True)
    assert status.stdout == ""


def test_committed_evaluations_keep_per_episode_records_that_a_re_evaluation_reproduces():
    """Every evaluation file of the committed default comparison keeps one value per held-out episode beside its
    means, and the means are their averages (by hand); re-evaluating the committed network of one run (and one
    reference platoon) on its first 3 scenes gives the same per-episode returns, collisions and vetoes (the
    oracle: `play` today, against files written by the sweep and `complete`)."""
    from platoon.evaluation import greedy_policy, play, reference_policy
    from platoon.madqn import load_network

    out = ROOT / "results" / "compare-default-before-screen"
    files = sorted(out.glob("*/*/seed*/*_eval.json"))
    assert len(files) >= 60
    for path in files:
        e = json.loads(path.read_text())
        assert e["seeds"] == e["eval_seeds"] and len(e["returns"]) == len(e["seeds"]) == e["episodes"], path
        for mean, per_episode in (("mean_return", "returns"), ("collision_rate", "collisions"),
                                  ("mean_vetoes", "vetoes"), ("mean_gap_keeping", "gap_keeping")):
            assert e[mean] == pytest.approx(np.mean(e[per_episode]), rel=1e-12), (path, mean)
    run = out / "low" / "noisynet" / "seed0"
    final = json.loads((run / "final_eval.json").read_text())
    config = load_network(run / "network.pt")[1]
    rows = play(greedy_policy(load_network(run / "network.pt")[0]), "low", final["seeds"][:3], config.env_config)
    assert [r["return"] for r in rows] == pytest.approx(final["returns"][:3], rel=1e-9)
    assert [int(r["crashed"]) for r in rows] == final["collisions"][:3] and \
        [r["vetoes"] for r in rows] == final["vetoes"][:3]
    refs = json.loads((out / "references.json").read_text())["low"]
    faster = refs["policies"]["constant:FASTER"]
    rows = play(reference_policy("constant:FASTER"), "low", faster["seeds"][:2], refs["scene"]["env_config"])
    assert [r["return"] for r in rows] == pytest.approx(faster["returns"][:2], rel=1e-9)


def test_what_each_part_did_by_hand(tmp_path):
    """Three seeds on scenes 200-201. Demonstrations, pre-trained - untrained: 35-15, 25-13, 45-15 = 20, 12, 30 ->
    mean 20.67, s = 9.018, half-width t_{2, 0.975} s / sqrt(3) = 4.303 x 5.207 = 22.40. RL, learner - pre-trained:
    20, 20, 20 -> [20, 20]. The layers, learner - unshielded: 50, 40, 50 -> 46.67, s = 5.774, half-width 14.34.
    Collision rate unshielded 0.5, 1.0, 0.0 -> 0.50, with the layers 0. The paper scene (no demonstrations, no
    layers): RL from the untrained network, learner - untrained = 40, 32, 50 (the same s), nothing for the rest."""
    def ev(returns, collision_rate=0.0, **extra):
        return {"mean_return": float(np.mean(returns)), "returns": returns, "seeds": [200, 201],
                "collision_rate": collision_rate, **extra}

    untrained = [[10.0, 20.0], [12.0, 14.0], [8.0, 22.0]]
    pretrained = [[30.0, 40.0], [20.0, 30.0], [40.0, 50.0]]
    learner = [[50.0, 60.0], [45.0, 45.0], [60.0, 70.0]]
    off = [([0.0, 10.0], 0.5), ([5.0, 5.0], 1.0), ([20.0, 10.0], 0.0)]
    runs = compare.comparison("default", ("low",), ("noisynet",), [0, 1, 2], tmp_path / "d", scenes=(200, 201))
    paper = compare.comparison("paper", ("low",), ("noisynet",), [0, 1, 2], tmp_path / "p", scenes=(200, 201))
    for k, (run, twin) in enumerate(zip(runs, paper)):
        for folder, files in ((run.folder, {"untrained": ev(untrained[k]), "pretrained": ev(pretrained[k]),
                                            "final": ev(learner[k], unshielded=ev(off[k][0], off[k][1]))}),
                              (twin.folder, {"untrained": ev(untrained[k]), "final": ev(learner[k])})):
            folder.mkdir(parents=True)
            for name, content in files.items():
                (folder / f"{name}_eval.json").write_text(json.dumps(content))
    row = tables.contributions(runs)[("low", "noisynet")]
    means = (row["untrained"], row["pretrained"], row["learner"], row["unshielded"])
    assert means == pytest.approx((43 / 3, 35.0, 55.0, 25 / 3))
    assert row["demonstrations"] == pytest.approx((20.667, 20.667 - 22.40, 20.667 + 22.40), abs=0.01)
    assert row["rl"] == pytest.approx((20.0, 20.0, 20.0))
    assert row["layers"] == pytest.approx((46.667, 46.667 - 14.34, 46.667 + 14.34), abs=0.01)
    assert (row["collision_rate_unshielded"], row["collision_rate"]) == (0.5, 0.0)
    assert tables.format_contributions({("low", "noisynet"): row}).splitlines()[2] == (
        "| low / NoisyNet-MADQN | 3 | 14.3 | 35.0 | 55.0 | 8.3 | +20.7 [-1.7, +43.1] | +20.0 [+20.0, +20.0] "
        "(pre-trained) | +46.7 [+32.3, +61.0] | 0.50 -> 0.00 |")
    for run in runs:  # a run trained before its pre-trained network was saved: imitation and RL read together
        (run.folder / "pretrained_eval.json").unlink()
    assert tables.format_contributions(tables.contributions(runs)).splitlines()[2].startswith(
        "| low / NoisyNet-MADQN | 3 | 14.3 | not saved | 55.0 | 8.3 | in RL's column | +40.7 [+18.3, +63.1] "
        "(untrained, with the demonstrations) |")
    bare = tables.contributions(paper)[("low", "noisynet")]
    assert bare["demonstrations"] is None and bare["layers"] is None and bare["unshielded"] is None
    assert bare["rl"] == pytest.approx((40.667, 40.667 - 22.40, 40.667 + 22.40), abs=0.01)
    assert tables.format_contributions({("low", "noisynet"): bare}).splitlines()[2].endswith(
        "| no demonstrations | 55.0 | no layers | - | +40.7 [+18.3, +63.1] (untrained) | - | 0.00 |")


def test_the_cost_table_by_hand(tmp_path):
    """Two NoisyNet-MADQN runs (training 100 s and 300 s, whole runs 1800 s and 5400 s) and one MADQN run (50 s,
    3600 s): means 200 / 3600 s and 2.00 hours, then 50 / 3600 s and 1.00 hour; all three: 150 / 3600 s, 3.00 hours."""
    runs = compare.comparison("default", ("low",), ("noisynet", "madqn"), [0, 1], tmp_path)
    for run, (train, whole) in zip(runs, ((100.0, 1800.0), (300.0, 5400.0), (50.0, 3600.0))):
        run.folder.mkdir(parents=True)
        (run.folder / "final_eval.json").write_text(json.dumps({"mean_return": 0.0, "train_wall_s": train,
                                                                "this_call_s": whole}))
    assert tables.format_cost(runs).splitlines()[2:] == ["| low / NoisyNet-MADQN | 2 | 200 | 3600 | 2.00 |",
                                                          "| low / MADQN | 1 | 50 | 3600 | 1.00 |",
                                                          "| all | 3 | 150 | 3600 | 3.00 |"]


def test_a_plan_names_the_learners_its_comparison_trains(tmp_path, monkeypatch):
    """A preset's `Plan` says which learners its comparison trains when none are given, in the module and in
    `python -m platoon compare`'s default; learners given replace them. Every plan trains the paper's two first (the
    default's may add the noise-free network, as the safety screen decides: test_safety_screen)."""
    from platoon import cli

    assert all(plan.learners[:2] == ("noisynet", "madqn") for plan in compare.PLANS.values())
    assert all(plan.learners == ("noisynet", "madqn") for p, plan in compare.PLANS.items() if p != "default")
    monkeypatch.setitem(compare.PLANS, "paper", compare.Plan(range(2), (200, 201), ("noisynet", "noisefree")))
    runs = compare.comparison("paper", ("low",), out=tmp_path)
    assert [(r.cell, r.seed) for r in runs] == [("low/noisynet", 0), ("low/noisynet", 1), ("low/noisefree", 0),
                                                ("low/noisefree", 1)]
    assert [r.config.sigma0 for r in runs] == [PRESETS["paper"]["sigma0"]] * 2 + [0.0, 0.0]
    assert runs[0].scenes == (200, 201)
    assert {r.cell for r in compare.comparison("paper", ("low",), ("madqn",), out=tmp_path)} == {"low/madqn"}
    asked = []

    def planned(preset, densities, algos, *args):  # what the command asks for, then stop before training
        asked.append(tuple(algos))
        raise ValueError("stop here")

    monkeypatch.setattr(compare, "comparison", planned)
    for argv, learners in ((["--preset", "paper"], ("noisynet", "noisefree")), (["--preset", "dqfd-20"],
                           ("noisynet", "madqn")), (["--preset", "default"], compare.PLANS["default"].learners),
                           (["--preset", "paper", "--algos", "madqn"], ("madqn",))):
        with pytest.raises(SystemExit):
            cli.main_compare([*argv, "--out", str(tmp_path / "o"), "--figures", str(tmp_path / "f")])
        assert asked.pop() == learners, argv


def test_the_noise_free_learner_is_a_cell_of_its_own_with_its_own_verdict(tmp_path):
    """A comparison with the noise-free learner: its cell `low/noisefree` is NoisyNet-MADQN with σ0 = 0, grouped as
    its own learner. Made-up returns: NoisyNet-MADQN 10, 11, 12 against the noise-free 0, 1, 2 -> +10 with a Welch
    interval above 0 (a difference of 10 with s = 1 in both: half-width t_{4, 0.975} sqrt(2/3) = 2.776 x 0.816 =
    2.27), so NoisyNet-MADQN is better; the paper has no Table 2 value for it."""
    runs = compare.comparison("default", ("low",), ("noisynet", "noisefree"), [0, 1, 2], tmp_path, {"episodes": 5})
    free = [r for r in runs if r.cell == "low/noisefree"]
    assert len(free) == 3 and all(r.config.algo == "noisynet" and r.config.sigma0 == 0.0 for r in free)
    assert all(r.folder == tmp_path / "low" / "noisefree" / f"seed{r.seed}" for r in free)
    for run in runs:
        value = 10.0 + run.seed if run not in free else float(run.seed)
        run.folder.mkdir(parents=True)
        (run.folder / "final_eval.json").write_text(json.dumps({"mean_return": value}))
        with open(run.folder / "episodes.csv", "w", newline="") as f:
            w = csv.DictWriter(f, ["episode", "return"])
            w.writeheader()
            w.writerows({"episode": e, "return": value} for e in range(1, 6))
    assert sorted(tables.finished(runs)) == [("low", "noisefree"), ("low", "noisynet")]
    assert tables.verdicts(runs, reps=200) == []  # no MADQN: no paper verdict
    rows = tables.verdicts(runs, reps=200, pair=("noisynet", "noisefree"))
    held_out = rows[1]
    assert held_out["diff"] == pytest.approx(10.0) and held_out["verdict"] == "NoisyNet-MADQN better"
    assert held_out["diff_ci"] == pytest.approx((10.0 - 2.27, 10.0 + 2.27), abs=0.01)
    text = tables.format_verdicts(rows)
    assert "| NoisyNet-MADQN mean (IQM [CI]) | noise-free (σ0 = 0) mean (IQM [CI]) |" in text
    assert "P(NoisyNet > noise-free)" in text and "+10.0 [+7.7, +12.3]" in text
    table2 = tables.format_table2(runs)
    assert "| low | noise-free (σ0 = 0) | 3 | 1 [" in table2 and table2.splitlines()[3].endswith("] | |")
    with pytest.raises(ValueError, match="valid: noisynet, madqn, noisefree"):
        compare.comparison("default", ("low",), ("noise",), [0], tmp_path / "x")
