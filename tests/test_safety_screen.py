"""Step 6, the safety screen (platoon.safety_screen): its grid, its rule checked by hand on made-up scores, the
per-seed metrics read from run files against hand computation, the noise control against scipy, and its
command's report."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as scipy_stats

from platoon import safety_screen as screen
from platoon.madqn import TrainConfig
from platoon.scenes import DENSITIES

ROOT = Path(__file__).resolve().parents[1]
SEEDS = range(3)


def scores(**per_option):
    """{option: (collision, vs_constant, vs_teacher)} -> metrics of one cell per option, the same on every seed."""
    return {o: {s: dict(zip(screen.METRICS, v)) for s in SEEDS} for o, v in per_option.items()}


def test_the_grid_is_equal_for_both_algorithms_and_spells_out_what_it_tries():
    first = screen.cells()
    assert len(first) == len(DENSITIES) * 2 * len(screen.SHIELD)
    for name, values in first.items():
        density, algo, shield, value = name.split("/")
        config = TrainConfig.from_dict(values)  # every cell is a valid config
        assert (config.density, config.algo, config.episodes) == (density, algo, 200)
        assert {k: getattr(config, k) for k in screen.OFF} == screen.SHIELD[shield]
        assert value == screen.CURRENT[algo]
    assert [len(v) for v in screen.EXPLORATION.values()] == [3, 3]
    assert TrainConfig.from_dict(first["low/noisynet/layers/sigma0-0.05"]).sigma0 == 0.05
    assert TrainConfig.from_dict(screen.cells(values={"noisynet": ["sigma0-0"], "madqn": ["eps-0"]})[
        "high/noisynet/layers/sigma0-0"]).sigma0 == 0.0
    curriculum = TrainConfig.from_dict(first["middle/madqn/teach-curriculum/eps-0.1"])
    assert curriculum.unshielded_episodes == 50 and curriculum.store_proposed and curriculum.veto_penalty == 10.0


def test_the_cells_stay_what_they_were_when_the_defaults_take_the_screens_choice(monkeypatch):
    """The winner becomes the default; the screen's runs must still resume and be read after that: a default preset
    carrying another choice (σ0 0, ε floor 0, teaching on) leaves every cell's config unchanged."""
    before = screen.cells(values={a: list(screen.EXPLORATION[a]) for a in screen.ALGOS})
    chosen = {**screen.SHIELD["teach-curriculum"], "sigma0": 0.0, "eps_end": 0.0, "eps_decay_episodes": 50}
    monkeypatch.setitem(screen.PRESETS, "default", chosen)
    after = screen.cells(values={a: list(screen.EXPLORATION[a]) for a in screen.ALGOS})
    assert after == before
    assert TrainConfig.from_dict(after["low/madqn/layers/eps-0.05"]).sigma0 == 0.05  # madqn cells hold σ0 too


def test_the_rule_takes_the_safe_options_first_then_the_return():
    """By hand: the lowest collision rate is B's 0.20; C (0.24) is within 0.05 of it, A (0.50) is not. Of B and C,
    C has the higher return against the best constant (5 > 3), so C, although A's return (9) is the highest."""
    metrics = scores(A=(0.50, 9.0, -1.0), B=(0.20, 3.0, -7.0), C=(0.24, 5.0, -5.0))
    choice = screen.choose({o: [o] for o in "ABC"}, metrics, SEEDS)
    assert choice["eligible"] == ["B", "C"] and choice["chosen"] == "C"
    assert choice["scores"]["C"] == pytest.approx({"collision": 0.24, "vs_constant": 5.0, "vs_teacher": -5.0})
    # a tie in return among the eligible goes to the earlier option, today's first
    tied = screen.choose({o: [o] for o in "ABC"}, scores(A=(0.1, 2.0, 0), B=(0.12, 2.0, 0), C=(0.3, 8.0, 0)), SEEDS)
    assert tied["chosen"] == "A" and tied["eligible"] == ["A", "B"]
    # an option pools its cells and seeds: the mean over all of them
    pooled = {"x1": {0: dict(collision=0.0, vs_constant=1.0, vs_teacher=0.0)},
              "x2": {0: dict(collision=1.0, vs_constant=3.0, vs_teacher=0.0)}}
    assert screen.choose({"X": ["x1", "x2"]}, pooled, [0])["scores"]["X"]["vs_constant"] == 2.0
    missing = {**metrics, "B": {0: metrics["B"][0]}}
    assert screen.choose({o: [o] for o in "ABC"}, missing, SEEDS)["chosen"] is None


def test_the_metrics_are_read_from_the_runs_and_the_references_by_hand(tmp_path):
    """One run's final_eval.json (made up): mean return 150, unshielded collision rate 0.3; the references' best
    constant scores 130 (FASTER over IDLE's 120), the scripted platoon 160: +20 and -10. A run without its
    unshielded evaluation is not counted yet."""
    refs = {"low": {"scripted": {"mean_return": 160.0}, "constant:IDLE": {"mean_return": 120.0},
                    "constant:FASTER": {"mean_return": 130.0}, "random": {"mean_return": 500.0}}}
    name = "low/noisynet/layers/sigma0-0.05"
    for seed, final in ((0, {"mean_return": 150.0, "unshielded": {"collision_rate": 0.3}}), (1, {"mean_return": 1.0})):
        folder = tmp_path / name / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "final_eval.json").write_text(json.dumps(final))
    metrics = screen.seed_metrics(tmp_path, [name], refs)
    assert metrics == {name: {0: {"collision": 0.3, "vs_constant": 20.0, "vs_teacher": -10.0}}}


def test_the_noise_control_is_a_t_interval_over_seeds_of_the_density_means():
    """σ0 = 0 minus the chosen σ0 per seed, averaged over the densities, and scipy's t interval of those."""
    rng = np.random.default_rng(0)
    metrics, by_hand = {}, []
    for seed in SEEDS:
        gaps = []
        for d in DENSITIES:
            zero, chosen = rng.normal(0, 5), rng.normal(2, 5)
            for value, v in (("sigma0-0", zero), ("sigma0-0.05", chosen), ("sigma0-0.02", -50.0)):
                metrics.setdefault(screen.cell_name(d, "noisynet", "teach", value), {})[seed] = {
                    "collision": 0.0, "vs_constant": v, "vs_teacher": 0.0}
            gaps.append(zero - chosen)
        by_hand.append(np.mean(gaps))
    control = screen.noise_control(metrics, "teach", "sigma0-0.05", SEEDS)
    low, high = scipy_stats.t.interval(0.95, len(by_hand) - 1, loc=np.mean(by_hand), scale=scipy_stats.sem(by_hand))
    assert control["per_seed"] == pytest.approx(by_hand) and control["interval"] == pytest.approx((low, high))
    assert control["third_learner"] == (low <= 0 <= high) and control["against"] == "sigma0-0.05"
    # σ0 = 0 chosen: it is held against the better of the noisy values (0.05 here, 0.02 scores -50)
    assert screen.noise_control(metrics, "teach", "sigma0-0", SEEDS)["against"] == "sigma0-0.05"
    assert screen.noise_control(metrics, "layers", "sigma0-0.05", SEEDS) is None  # nothing run on that shield


def test_the_report_reads_what_has_finished_and_refuses_an_empty_screen(tmp_path, capsys):
    """`--report` trains nothing. On an empty screen it is one line and writes nothing; with one finished run (its
    final_eval.json made up) and the reference platoons of the scenes cached (copied from the record of the default
    setting, the same scenes 200-219), its summary holds that run and how many of each option's runs have finished,
    and the figure."""
    from platoon.cli_screens import main_safety
    from platoon.runs import RunFileError

    out = tmp_path / "screen"
    out.mkdir()
    shutil.copy(ROOT / "results" / "compare-default-before-screen" / "references.json", out / "references.json")
    with pytest.raises(RunFileError, match="no finished runs"):
        main_safety(["--report", "--out", str(out), "--figures", str(tmp_path / "f")])
    assert not (out / "summary.md").exists() and not (tmp_path / "f").exists()
    run = out / "high" / "madqn" / "teach" / "eps-0.1" / "seed2"
    run.mkdir(parents=True)
    (run / "final_eval.json").write_text(json.dumps({"mean_return": 100.0, "unshielded": {"collision_rate": 0.4}}))
    assert main_safety(["--report", "--out", str(out), "--figures", str(tmp_path / "f")]) == 0
    summary = (out / "summary.md").read_text()
    assert "| teach | not scored yet: 1 of 30 runs |" in summary and "only chooses" in summary
    assert "| layers | not scored yet: 0 of 30 runs |" in summary  # 3 densities x 2 algorithms x 5 seeds
    assert "| high/madqn/teach/eps-0.1 | 1 | 0.400 |" in summary
    assert "stage 1 chose nothing yet" in capsys.readouterr().out
    assert (tmp_path / "f" / "safety_screen.png").stat().st_size > 10_000
    with pytest.raises(SystemExit):
        main_safety(["--report", "--episodes", "3", "--out", str(out)])
    assert "the screen's grid is fixed" in capsys.readouterr().err


def test_the_whole_screen_on_made_up_runs_chooses_then_asks_for_stage_2(tmp_path):
    """Made-up final_eval.json files for every run (the reference platoons cached from the default setting's record
    of the same scenes): stage 1 is chosen from them, stage 2's 12 cells are asked for on the choice, and once those
    are on disk too each algorithm's exploration is chosen and the noise control computed; the summary and the
    figure are drawn at each point. The safest shield here is teach-curriculum (collision 0.1 against 0.5 and 0.3)."""
    from platoon import figures

    shutil.copy(ROOT / "results" / "compare-default-before-screen" / "references.json", tmp_path / "references.json")
    collision = {"layers": 0.5, "teach": 0.3, "teach-curriculum": 0.1}
    gain = {"sigma0-0.05": 0.0, "sigma0-0.02": 4.0, "sigma0-0": 1.0, "eps-0.1": 0.0, "eps-0.05": -3.0, "eps-0": -6.0}

    def write(names):
        for name in names:
            _, _, shield, value = name.split("/")
            for seed in screen.SEEDS:
                folder = tmp_path / name / f"seed{seed}"
                folder.mkdir(parents=True)
                final = {"mean_return": 150.0 + gain[value] + seed, "unshielded": {"collision_rate": collision[shield]}}
                (folder / "final_eval.json").write_text(json.dumps(final))

    write(screen.cells())
    result = screen.screen(tmp_path, progress=False)
    assert result["shield"]["chosen"] == "teach-curriculum" and result["shield"]["eligible"] == ["teach-curriculum"]
    assert sorted(result["to_train"]) == sorted(f"{d}/{a}/teach-curriculum/{v}" for d in DENSITIES
                                                for a in screen.ALGOS for v in list(screen.EXPLORATION[a])[1:])
    assert all(c["chosen"] is None for c in result["exploration"].values()) and result["noise"] is None
    assert "| sigma0-0.02 | not scored yet: 0 of 15 runs |" in screen.format_screen(result)  # 3 densities x 5 seeds
    write(result["to_train"])
    result = screen.screen(tmp_path, progress=False)
    assert {a: c["chosen"] for a, c in result["exploration"].items()} == {"noisynet": "sigma0-0.02", "madqn": "eps-0.1"}
    noise = result["noise"]
    assert noise["against"] == "sigma0-0.02" and noise["per_seed"] == pytest.approx([-3.0] * len(screen.SEEDS))
    assert not noise["third_learner"]  # -3 on every seed: the interval is a point, it excludes 0
    text = screen.format_screen(result)
    assert "excludes 0" in text and "| high/madqn/teach-curriculum/eps-0 | 5 | 0.100 |" in text
    figures.plot_safety_screen(result, tmp_path / "screen.png")
    assert (tmp_path / "screen.png").stat().st_size > 10_000


def test_training_defaults_are_the_committed_screens_choice_or_todays_until_it_has_chosen():
    """The winner becomes the default: TrainConfig's defaults carry the fields the committed screen chose, or today's
    (no shield teaching, the last screen's exploration) while it has not chosen both stages."""
    result = screen.screen(screen.OUT, progress=False)
    fields = screen.chosen_fields(result)
    defaults = TrainConfig()
    wrong = {k: (getattr(defaults, k), v) for k, v in fields.items() if getattr(defaults, k) != v}
    assert not wrong, f"set TrainConfig's defaults to the screen's choice, {{field: (default, chosen)}}: {wrong}"


def test_the_confirmation_has_the_noise_free_learner_exactly_where_the_screen_could_not_tell():
    """The default's confirmation (compare.PLANS) trains the noise-free network as a third learner if and only if the
    committed screen's interval of σ0 = 0 - the chosen σ0 contains 0 (`noise_control`)."""
    from platoon import compare

    noise = screen.screen(screen.OUT, progress=False)["noise"]
    assert noise is not None, "the committed screen has not finished stage 2: the confirmation cannot be planned"
    assert ("noisefree" in compare.PLANS["default"].learners) == noise["third_learner"], noise["interval"]


def test_the_chosen_fields_follow_both_stages():
    made_up = {"shield": {"chosen": None}, "exploration": {}}
    today = {**screen.SHIELD["layers"], "sigma0": 0.05, "eps_end": 0.1, "eps_decay_episodes": 100}
    assert screen.chosen_fields(made_up) == today
    made_up = {"shield": {"chosen": "teach"}, "exploration": {"noisynet": {"chosen": "sigma0-0"},
                                                             "madqn": {"chosen": None}}}
    assert screen.chosen_fields(made_up) == today  # stage 2 of one algorithm still open: today's
    made_up["exploration"]["madqn"]["chosen"] = "eps-0"
    assert screen.chosen_fields(made_up) == {**screen.SHIELD["teach"], "sigma0": 0.0, "eps_end": 0.0,
                                             "eps_decay_episodes": 100}
