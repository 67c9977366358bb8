"""The course cannot go stale: every default, seed count and scene range that the notebooks' prose quotes is checked
here against today's code and the committed results. A fact is (notebook, pattern, what today's code says); its
pattern must be found in the notebook's markdown, so a fact that was rephrased away fails until it is checked
again. Results the prose does not quote are printed by the notebooks' cells (each ends with "What we found")."""
import functools
import json
import math
import re
from dataclasses import asdict
from pathlib import Path

import pytest

from platoon import ceiling, compare, evaluation, goals, tables
from platoon import safety_screen, scenes
from platoon.madqn import TrainConfig
from platoon.env import PlatoonOvertakingEnv
from platoon.planner import PlannerBudget
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.settings import PAPER_EXPLORATION, PRESETS

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = {p.name[:2]: p for p in sorted((ROOT / "notebooks").glob("*.ipynb"))}


def span(seeds) -> str:
    """(200, ..., 219) -> "200-219"."""
    seeds = list(seeds)
    return f"{seeds[0]}-{seeds[-1]}"


def share(fraction: float) -> str:
    return {0.25: "a quarter", 0.5: "half", 0.75: "three quarters"}[fraction]


def finished_runs(preset: str) -> int:
    return sum(len(g) for g in tables.finished(compare.comparison(preset, out=ROOT / compare.default_out(preset)))
               .values())


D = TrainConfig()
FACTS = [  # (notebook, pattern with groups, today's value of the groups)
    ("05", r"falling linearly from (\S+) to (\S+) over\s+(\d+) episodes",
     lambda: (f"{D.eps_start:g}", f"{D.eps_end:g}", str(D.eps_decay_episodes))),
    ("05", r"`HELD_OUT_SEEDS`, env seeds (\d+-\d+)", lambda: span(evaluation.HELD_OUT_SEEDS)),
    ("05", r"`compare.CONFIRMATION_SCENES`,\s+(\d+-\d+)", lambda: span(compare.CONFIRMATION_SCENES)),
    ("05", r"`PERIODIC_EVAL_SEEDS`, (\d+-\d+)", lambda: span(evaluation.PERIODIC_EVAL_SEEDS)),
    ("05", r"Rewards are scaled by ([\d.]+) inside the learner", lambda: f"{D.reward_scale:g}"),
    ("05", r"(\d+) scripted episodes in a demonstration buffer", lambda: str(D.demo_episodes)),
    ("05", r"([\d,]+) pre-training steps on them alone, then (\w+) of every minibatch",
     lambda: (f"{D.demo_pretrain_steps:,}", share(D.demo_fraction))),
    ("06", r"held-out greedy\s+evaluation on env seeds (\d+-\d+)", lambda: span(evaluation.HELD_OUT_SEEDS)),
    ("07", r"training seeds \| (\d+-\d+) in a confirmation, (\d+-\d+) in a record",
     lambda: (span(compare.CONFIRMATION_SEEDS), span(compare.RECORD_SEEDS))),
    ("07", r"env seeds (\d+-\d+) in a confirmation, (\d+-\d+) in a record",
     lambda: (span(compare.CONFIRMATION_SCENES), span(evaluation.HELD_OUT_SEEDS))),
    ("07", r"(\d+) episodes \(the paper's\), a greedy evaluation every (\d+) episodes on env seeds (\d+-\d+)",
     lambda: (str(D.episodes), str(D.eval_every), span(D.eval_seeds))),
    ("07", r"with (\d+) training seeds in a confirmation \((\d+) in\s+a record\)",
     lambda: (str(len(compare.CONFIRMATION_SEEDS)), str(len(compare.RECORD_SEEDS)))),
    ("07", r"(\d+) fresh\s+training seeds \((\d+-\d+)\), held out on (\d+) fresh scenes \((\d+-\d+)\)",
     lambda: (str(len(compare.CONFIRMATION_SEEDS)), span(compare.CONFIRMATION_SEEDS),
              str(len(compare.CONFIRMATION_SCENES)), span(compare.CONFIRMATION_SCENES))),
    ("07", r"held-out episodes \((\d+) in a confirmation, (\d+) in a record\)",
     lambda: (str(len(compare.CONFIRMATION_SCENES)), str(len(evaluation.HELD_OUT_SEEDS)))),
    ("07", r"\((\d+) in a confirmation, (\d+) in a\s+record;",
     lambda: (str(len(compare.CONFIRMATION_SEEDS)), str(len(compare.RECORD_SEEDS)))),
    ("07", r"the\s+exploration that screen chose, σ0 ([\d.]+) and ε floor ([\d.]+)\) and",
     lambda: (f"{D.sigma0:g}", f"{D.eps_end:g}")),
    ("07", r"demonstrations, and the exploration its screen chose, σ0 ([\d.]+) and ε floor ([\d.]+)\)",
     lambda: (f"{PAPER_EXPLORATION['sigma0']:g}", f"{PAPER_EXPLORATION['eps_end']:g}")),
    ("07", r"compare --report` drew it from\s+its (\d+) committed runs", lambda: str(finished_runs("default"))),
    ("07", r"--preset default-before-shield\s+--report` drew it from its (\d+) committed runs",
     lambda: str(finished_runs("default-before-shield"))),
    ("07", r"\(the paper: 2\); the default's after the safety screen (\d+-\d+) \|",
     lambda: span(compare.SAFETY_CONFIRMATION_SEEDS)),
    ("07", r"in a record \(`compare.PLANS`\); the default's after the safety screen (\d+-\d+) \|",
     lambda: span(compare.SAFETY_CONFIRMATION_SCENES)),
    ("07", r"once more on (\d+) fresh seeds \((\d+-\d+)\) and (\d+) fresh scenes \((\d+-\d+)\)",
     lambda: (str(len(compare.SAFETY_CONFIRMATION_SEEDS)), span(compare.SAFETY_CONFIRMATION_SEEDS),
              str(len(compare.SAFETY_CONFIRMATION_SCENES)), span(compare.SAFETY_CONFIRMATION_SCENES))),
    ("07", r"as `python -m platoon compare --report` drew it from\s+its \d+ committed runs \(seeds (\d+-\d+), "
           r"scenes (\d+-\d+);",
     lambda: (span(compare.SAFETY_CONFIRMATION_SEEDS), span(compare.SAFETY_CONFIRMATION_SCENES))),
    ("05", r"`compare.SAFETY_CONFIRMATION_SCENES`, (\d+-\d+)", lambda: span(compare.SAFETY_CONFIRMATION_SCENES)),
    ("07", r"if the mean\s+return moves by less than (\d+)%", lambda: f"{ceiling.TOLERANCE:.0%}".rstrip("%")),
    ("07", r"followed by a \*base policy\* \(the scripted platoon, or every AV on (\w+)\)",
     lambda: tuple(b for b in PlannerBudget().bases if b != "scripted")[0]),
    ("07", r"compare --preset paper --report` drew it from its\s+(\d+) committed runs",
     lambda: str(finished_runs("paper"))),
    ("07", r"the planner gets a third base: every AV on (\w+) \(`ceiling.unshielded_budget`\)",
     lambda: ceiling.unshielded_budget().bases[2]),
    ("07", r"An AV cannot drive slower than (\d+) m/s and the default scene's HDVs drive at (\d+)-(\d+) m/s",
     lambda: (f"{PlatoonOvertakingEnv.default_config()['target_speeds'][0]:g}",
              *(f"{v:g}" for v in DEFAULT_ENV_CONFIG["hdv_target_speed"]))),
]


def planned_runs(preset: str) -> int:
    return len(compare.comparison(preset, out=ROOT / compare.default_out(preset)))


def complete_runs(preset: str) -> str:
    """How many runs the preset's comparison plans, where every one has finished (the docs call it complete)."""
    done, planned = finished_runs(preset), planned_runs(preset)
    return str(planned) if done == planned else f"{done} of {planned} (not complete)"


def complete_cells(preset: str) -> tuple[str, str]:
    """The densities whose every planned run has finished, and how many seeds each learner has there."""
    runs = compare.comparison(preset, out=ROOT / compare.default_out(preset))
    done = tables.finished(runs)
    planned = {}
    for run in runs:
        planned.setdefault(run.config.density, set()).add(tables.learner(run))
    seeds = len(compare.SAFETY_CONFIRMATION_SEEDS)
    whole = [d for d in scenes.DENSITIES if all(len(done.get((d, name), [])) == seeds for name in planned.get(d, ()))]
    return (" and ".join(whole) if len(whole) < 3 else f"{whole[0]}, {whole[1]} and {whole[2]}"), str(seeds)


@functools.lru_cache(maxsize=1)
def safety() -> dict:
    """The committed safety screen, read (`safety_screen.screen`)."""
    return safety_screen.screen(safety_screen.OUT)


def safety_collisions() -> tuple[str, str]:
    """The lowest and highest unshielded collision rate over the safety screen's options, in per cent."""
    rates = [v["collision"] for stage in (safety()["shield"], *safety()["exploration"].values())
             for v in stage["scores"].values()]
    return str(round(100 * min(rates))), str(round(100 * max(rates)))


def safety_choice() -> tuple[str, str]:
    fields = safety_screen.chosen_fields(safety())
    return f"{fields['sigma0']:g}", f"{fields['eps_end']:g}"


def safety_shield_margin() -> str:
    """How far stage 1's choice led the next option in learner - best constant, rounded up to whole points."""
    scores = {k: v["vs_constant"] for k, v in safety()["shield"]["scores"].items()}
    chosen = safety()["shield"]["chosen"]
    return str(math.ceil(scores[chosen] - max(v for k, v in scores.items() if k != chosen)))


def safety_noise() -> tuple[str, str]:
    noise = safety()["noise"]
    return noise["against"].removeprefix("sigma0-"), f"{sum(noise['per_seed']) / len(noise['per_seed']):+.1f}"


def unshielded_planner(density: str, budget: PlannerBudget) -> dict[str, dict]:
    """The planner's episodes on the default scene's unshielded twin at `budget` (results/ceiling.json), by scene."""
    key = ceiling.scene_key(density, scenes.unshielded(DEFAULT_ENV_CONFIG), budget)
    return ceiling.read_ceiling(ROOT / ceiling.CACHE).get(key, {})


def two_base_crashes() -> tuple[str, ...]:
    """The unshielded planner at the two-base budget: crashes and scenes at middle and high density, scenes at low,
    the latest crash's step."""
    rows = {d: list(unshielded_planner(d, PlannerBudget()).values()) for d in scenes.DENSITIES}
    crashed = lambda d: sum(r["crashed"] for r in rows[d])  # noqa: E731
    assert crashed("low") == 0, "the docs say none at low density"
    last = max(r["steps"] for d in rows for r in rows[d] if r["crashed"])
    return tuple(str(n) for n in (crashed("middle"), len(rows["middle"]), crashed("high"), len(rows["high"]),
                                  len(rows["low"]), last))


def scene_402() -> tuple[str, ...]:
    """The unshielded planner on middle-density scenes 402-404: scene 402 at the two-base budget (its crash's step
    and return) and at `unshielded_budget` (its steps and return), then 403 and 404 there (both crash; the later
    crash's step)."""
    two, three = (unshielded_planner("middle", b) for b in (PlannerBudget(), ceiling.unshielded_budget()))
    assert two["402"]["crashed"] and not three["402"]["crashed"] and three["403"]["crashed"] and three["404"]["crashed"]
    return ("402", str(two["402"]["steps"]), f"{two['402']['return']:.1f}", str(three["402"]["steps"]),
            f"{three['402']['return']:.1f}", "403", "404", str(max(three[s]["steps"] for s in ("403", "404"))))


CHOICE = r"σ0 ([\d.]+) for NoisyNet-MADQN and an ε\s+floor of ([\d.]+) for MADQN"
DOC_FACTS = [  # (file, pattern with groups, today's value of the groups)
    ("platoon/ceiling.py", r"On middle-density\s+scene (\d+) the planner with the two bases rear-ends an HDV at step "
     r"(\d+) \(return ([-\d.]+)\); with SLOWER as a third it\s+drives the (\d+) steps \(\+([\d.]+)\)\. On "
     r"scenes (\d+) and (\d+) it still crashes within (\d+) steps", scene_402),
    ("docs/results.md", r"unshielded planner crashed in (\d+) of (\d+) middle-density scenes and (\d+) of (\d+) "
     r"high-density ones \(none of (\d+) at\s+low\), each within (\d+) steps", two_base_crashes),
    ("README.md", CHOICE, safety_choice),
    ("docs/results.md", CHOICE, safety_choice),
    ("README.md", r"crashes in about (\d+)-(\d+)% of its\s+episodes", safety_collisions),
    ("docs/results.md", r"crashes unshielded in about (\d+)-(\d+)% of its episodes", safety_collisions),
    ("docs/results.md", r"led learner - best constant by under (\d+) points", safety_shield_margin),
    ("docs/results.md", r"σ0 = 0 against σ0 ([\d.]+) is ([-+\d.]+) per seed on average", safety_noise),
    ("README.md", r"confirmation after the safety screen \(complete: (\d+) runs", lambda: complete_runs("default")),
    ("docs/results.md", r"after the safety screen is complete\*\* \((\d+) runs: fresh\s+"
     r"training seeds (\d+-\d+), fresh scenes (\d+-\d+)",
     lambda: (complete_runs("default"), span(compare.SAFETY_CONFIRMATION_SEEDS),
              span(compare.SAFETY_CONFIRMATION_SCENES))),
    ("docs/results.md", r"(\d+) fresh training seeds \((\d+-\d+)\) per cell, held out on (\d+) fresh scenes "
     r"\((\d+-\d+)\),", lambda: (str(len(compare.SAFETY_CONFIRMATION_SEEDS)), span(compare.SAFETY_CONFIRMATION_SEEDS),
                                  str(len(compare.SAFETY_CONFIRMATION_SCENES)),
                                  span(compare.SAFETY_CONFIRMATION_SCENES))),
    ("docs/results.md", r"Its cells at (\w+(?:(?:, | and )\w+)*) density are complete "
     r"\(NoisyNet-MADQN, MADQN and the noise-free\s+network, (\d+) seeds each", lambda: complete_cells("default")),
]


@pytest.mark.parametrize("doc, pattern, today", DOC_FACTS, ids=[f"{d}:{p[:40]}" for d, p, _ in DOC_FACTS])
def test_the_docs_quote_todays_facts(doc, pattern, today):
    found = re.findall(pattern, (ROOT / doc).read_text(encoding="utf-8"))
    assert found, f"{doc} no longer says {pattern!r}: check the new wording and update DOC_FACTS"
    expected = today()
    stale = [f for f in found if f != expected]
    assert not stale, f"{doc} says {stale[0]} where today's code and results say {expected}"


def markdown(step: str) -> str:
    cells = json.loads(NOTEBOOKS[step].read_text(encoding="utf-8"))["cells"]
    return "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")


@pytest.mark.parametrize("step, pattern, today", FACTS, ids=[f"{s}:{p[:40]}" for s, p, _ in FACTS])
def test_the_prose_quotes_todays_facts(step, pattern, today):
    found = re.findall(pattern, markdown(step))
    assert found, f"notebook {step} no longer says {pattern!r}: check the new wording and update FACTS"
    expected = today()
    stale = [f for f in found if f != expected]
    assert not stale, f"notebook {step} says {stale[0]} where today's code and results say {expected}"


def test_the_defaults_the_facts_read_are_the_presets():
    """FACTS read TrainConfig() for the default setting: the preset "default" sets nothing on top of it."""
    assert PRESETS["default"] == {} and asdict(TrainConfig.from_dict(PRESETS["default"])) == asdict(D)


@pytest.mark.parametrize("step", ["05", "06", "07"])
def test_each_later_notebook_ends_with_what_it_found(step):
    cells = json.loads(NOTEBOOKS[step].read_text(encoding="utf-8"))["cells"]
    assert "".join(cells[-2]["source"]).startswith("## What we found") and cells[-1]["cell_type"] == "code"
    assert "print(" in "".join(cells[-1]["source"])


def test_quoted_quick_mode_times_match_the_readme():
    """Each notebook's "takes about N s" in quick mode is the README's course table figure."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for step, path in NOTEBOOKS.items():
        quoted = re.search(r"takes about (\d+) s on this project's 2-core CPU", markdown(step))
        row = re.search(rf"`notebooks/{path.name}`[^|]*\| [^|]*; (\d+) s \|", readme)
        assert quoted and row and quoted.group(1) == row.group(1), path.name


IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")  # a markdown image: ![alt](path)


def test_every_figure_the_course_and_the_docs_show_is_committed():
    """Each image a notebook, the README or a docs page shows is a file of the repo: a report moved or not drawn
    yet fails here with the page and the path, instead of a broken picture."""
    pages = [(ROOT / "notebooks", markdown(step)) for step in NOTEBOOKS]
    pages += [(path.parent, path.read_text(encoding="utf-8")) for path in [ROOT / "README.md",
                                                                           *sorted((ROOT / "docs").glob("*.md"))]]
    missing = [f"{folder.relative_to(ROOT)}: {link}" for folder, text in pages for link in IMAGE.findall(text)
               if not link.startswith("http") and not (folder / link).is_file()]
    assert not missing, "pages show figures that are not committed:\n" + "\n".join(missing)


INTERVAL = re.compile(r"[+-]?\d+(?:\.\d+)? \[[+-]?\d+(?:\.\d+)?, [+-]?\d+(?:\.\d+)?\]")  # "+9.2 [+0.4, +18.0]"


@pytest.mark.parametrize("doc", ["README.md", "docs/results.md", "docs/benchmarks.md", "docs/usage.md"])
def test_every_interval_the_docs_quote_is_in_a_committed_report(doc):
    """The README and docs quote intervals from the reports and summaries the commands write (figures/**/*.md,
    results/**/*.md); each must be there verbatim, so a result that changed, or a number typed by hand, fails here
    with its line."""
    reports = "\n".join(p.read_text(encoding="utf-8") for pattern in ("figures/**/*.md", "results/**/*.md")
                        for p in sorted(ROOT.glob(pattern)))
    lines = (ROOT / doc).read_text(encoding="utf-8").splitlines()
    stale = [f"line {i}: {q}" for i, line in enumerate(lines, 1) for q in INTERVAL.findall(line) if q not in reports]
    assert not stale, f"{doc} quotes intervals no committed report holds:\n" + "\n".join(stale)


def report_rows(path: Path, start: str, end: str) -> list[list[str]]:
    """The (density / learner) rows of one table of a committed report, between its heading `start` and `end`."""
    text = path.read_text(encoding="utf-8")
    section = text[text.index(start):text.index(end)]
    return [line.strip("| ").split(" | ") for line in section.splitlines() if re.match(r"\| (low|middle|high) / ", line)]


def spread(values: list[float]) -> str:
    """[0.20, 0.23, 0.22] -> "0.20-0.23"; one value alone when they agree to two places."""
    low, high = f"{min(values):.2f}", f"{max(values):.2f}"
    return low if low == high else f"{low}-{high}"


def collision_spreads(verdict: Path) -> tuple[dict[str, str], dict[str, str]]:
    """Per density, the spread over learners of the unshielded collision rate and of how far it is short of the goal
    (the goals table of `verdict`)."""
    rows = report_rows(verdict, "The goals", "What each part did")
    rates, short = {}, {}
    for row in rows:
        density = row[0].split(" / ")[0]
        rate, _, by = row[2].partition(": short by ")
        rates.setdefault(density, []).append(float(rate))
        short.setdefault(density, []).append(float(by))
    return {d: spread(v) for d, v in rates.items()}, {d: spread(v) for d, v in short.items()}


def test_what_the_results_page_says_of_the_goals_is_the_committed_report():
    """docs/results.md: on the default's first confirmation no cell meets the collision goal and none returns at
    least its teacher at low density (figures/default-before-shield/verdict.md, "The goals"). When the report
    changes, fix that sentence."""
    text = " ".join((ROOT / "docs" / "results.md").read_text(encoding="utf-8").split())
    assert "no cell meets the collision goal, and no cell returns at least its teacher at low density" in text
    rows = report_rows(ROOT / "figures" / "default-before-shield" / "verdict.md", "The goals", "What each part did")
    assert len(rows) == 6, "the goals table has one row per density and learner"
    assert all(": short by " in row[2] for row in rows)
    assert all(": short by " in row[4] for row in rows if row[0].startswith("low / "))


def test_what_the_results_page_says_of_the_confirmation_is_the_committed_report():
    """docs/results.md's section on the default's confirmation after the safety screen: which densities learned, the
    collision rates with the layers off and how far they are from the goal (against the first confirmation's),
    Table 2's last-interval ratios and what a run cost, each against the committed report (its intervals are
    checked by test_every_interval_the_docs_quote_is_in_a_committed_report). When the report changes, fix the text."""
    text = " ".join((ROOT / "docs" / "results.md").read_text(encoding="utf-8").split())
    assert finished_runs("default") == planned_runs("default"), "the section says the confirmation is complete"
    learned = {}
    for row in report_rows(ROOT / "figures" / "verdict.md", "Has each learner learned?", "The goals"):
        learned.setdefault(row[0].split(" / ")[0], []).append(row[8] == "yes")
    assert [d for d, v in learned.items() if all(v)] == ["low", "middle"] and not any(learned["high"])
    assert "Every learner learned at low and middle density and none at high density" in text
    assert "**Learned at low and middle density, not at high.**" in text
    rates, short = collision_spreads(ROOT / "figures" / "verdict.md")
    assert (f"the collision rate is {rates['low']} at low density, {rates['middle']} at middle and {rates['high']} at "
            f"high, against a goal of at most 0.10: short by {short['low']}, {short['middle']} and {short['high']}") in text
    percent = {d: "-".join(str(round(100 * float(x))) for x in v.split("-")) + "%" for d, v in rates.items()}
    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    assert (f"the learners still crash in {percent['low']}, {percent['middle']} and {percent['high']} of the "
            "episodes") in readme
    before, _ = collision_spreads(ROOT / "figures" / "default-before-shield" / "verdict.md")
    assert f"On the first confirmation it was {before['low']}, {before['middle']} and {before['high']}" in text
    table2 = (ROOT / "figures" / "table2.md").read_text(encoding="utf-8")
    ratios = re.findall(r"\| (?:low|middle|high) \| ([\d.]+) \| [\d.]+ \|", table2)[:3]  # training returns' ratios
    assert f"the last-interval ratios are {ratios[0]}, {ratios[1]} and {ratios[2]}" in text
    cost = {}
    for folder in ("", "default-before-shield"):
        metrics = (ROOT / "figures" / folder / "metrics.md").read_text(encoding="utf-8")
        cost[folder] = re.search(r"\| all \| (\d+) \| \d+ \| (\d+) \| ([\d.]+) \|", metrics).groups()
    runs, per_run, hours = cost[""]
    assert f"{per_run} s of wall time a run ({hours} h summed over the {runs} runs" in text
    assert f"against {cost['default-before-shield'][1]} s a run for the first confirmation" in text


def ceiling_rows(verdict: Path) -> dict[str, dict]:
    """The ceiling table of a committed report (`ceiling.format_ceiling`), by density: the planner's return and
    collision rate with the layers on and unshielded, its scenes, the headroom over the best constant platoon and
    the scripted one, and each learner's mean share of that headroom."""
    text = verdict.read_text(encoding="utf-8")
    section = text[text.index("The ceiling:"):]
    rows = {}
    for line in section.splitlines():
        cells = line.strip("| ").split(" | ")
        if cells[0] in scenes.DENSITIES and len(cells) == 8:
            on, off = re.fullmatch(r"([\d.]+) \(([\d.]+)\)", cells[4]).groups()
            best = re.fullmatch(r"([+-][\d.]+) \(constant:(\w+)\)", cells[5]).groups()
            shares = dict(re.findall(r"(?:; )?([^;]+?) ([+-][\d.]+) \[", cells[7]))
            rows[cells[0]] = {"scenes": cells[1], "planner": cells[2], "unshielded": cells[3].split(" (")[0],
                              "collisions": on, "collisions_off": off, "above_best": best[0], "best": best[1],
                              "above_scripted": cells[6], "shares": {k: float(v) for k, v in shares.items()}}
    return rows


def three(rows: dict[str, dict], key: str) -> str:
    """`key` of the low, middle and high rows as the docs write them: "a, b and c"."""
    low, middle, high = (rows[d][key] for d in scenes.DENSITIES)
    return f"{low}, {middle} and {high}"


def test_what_the_results_page_says_of_the_ceiling_is_the_committed_report():
    """docs/results.md and the README quote the planner's rows on both confirmations' 50 scenes (figures/verdict.md
    and figures/paper/verdict.md, "The ceiling"): its returns, collision rates and headroom, and how the learners'
    shares read (their intervals are checked by test_every_interval_the_docs_quote_is_in_a_committed_report).
    When the cache or the report changes, fix the text."""
    text = " ".join((ROOT / "docs" / "results.md").read_text(encoding="utf-8").split())
    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    rows = ceiling_rows(ROOT / "figures" / "verdict.md")
    low, middle, high = (rows[d] for d in scenes.DENSITIES)
    assert all(r["scenes"] == "50 of 50" and r["unshielded"] and r["collisions"] == "0.00" for r in rows.values())

    assert (f"the planner returns {three(rows, 'planner')} at low, middle and high density and never crashes: "
            f"{three(rows, 'above_best')} above the best constant platoon, and {three(rows, 'above_scripted')} "
            "above the scripted platoon") in text
    assert (f"the planner (with every AV on SLOWER as a third base) returns {three(rows, 'unshielded')} and "
            f"crashes in {three(rows, 'collisions_off')} of the scenes") in text
    assert float(high["unshielded"]) > float(high["planner"]), "at high density it returns more without the layers"
    assert all(0.7 < s < 0.9 for s in low["shares"].values()), "about four fifths of the headroom at low density"
    assert all(0 < s < 0.5 for s in middle["shares"].values()), "less than half at middle"
    assert all(s <= 0 for s in high["shares"].values()), "none at high"
    assert f"finds {round(float(high['above_best']))} points above pressing one button there" in text
    assert f"scenes finds {high['above_best']} above the best constant platoon at high density" in text
    assert f"({three(rows, 'above_best')} at low, middle and high density), NoisyNet-MADQN takes" in readme
    bound = goals.Goals().collision_unshielded
    assert float(low["collisions_off"]) <= bound < float(high["collisions_off"])
    assert middle["collisions_off"] == f"{bound:.2f}", "at the bound at middle density"
    assert (f"at low density it meets the collision goal unshielded ({low['collisions_off']}) and returns "
            f"{low['above_scripted']} over the teacher") in text
    assert (f"at middle density its collision rate unshielded is {middle['collisions_off']}, at the bound; at high "
            f"density {high['collisions_off']}, above it") in text
    paper = ceiling_rows(ROOT / "figures" / "paper" / "verdict.md")
    assert all(r["scenes"] == "50 of 50" and r["best"] == "SLOWER" and r["unshielded"] == r["planner"]
               and r["collisions"] == r["collisions_off"] == "0.00" for r in paper.values())
    p_low, p_middle, p_high = (paper[d] for d in scenes.DENSITIES)
    assert (f"the planner returns {p_low['planner']}, {p_middle['planner']} and {p_high['planner']} at low, middle "
            f"and high density and never crashes, {p_low['above_best']}, {p_middle['above_best']} and "
            f"{p_high['above_best']} above SLOWER") in text
    assert p_middle["shares"]["MADQN"] > 1 and "MADQN above the planner" in text


def test_what_the_results_page_says_of_the_first_confirmations_ceiling_is_the_committed_report():
    """docs/results.md quotes the planner's rows on the default's first confirmation, a record (scenes 300-349,
    figures/default-before-shield/verdict.md, "The ceiling"), and the learners' shares there. When the cache or the
    report changes, fix that bullet."""
    text = " ".join((ROOT / "docs" / "results.md").read_text(encoding="utf-8").split())
    rows = ceiling_rows(ROOT / "figures" / "default-before-shield" / "verdict.md")
    low, middle, high = (rows[d] for d in scenes.DENSITIES)
    assert all(r["scenes"] == "50 of 50" and r["best"] == "FASTER" and r["collisions"] == "0.00"
               for r in rows.values())

    assert (f"the planner returns {three(rows, 'planner')} at low, middle and high density and never crashes, "
            f"{three(rows, 'above_best')} above FASTER and {three(rows, 'above_scripted')} above the scripted "
            f"platoon; unshielded it returns {three(rows, 'unshielded')} and crashes in "
            f"{three(rows, 'collisions_off')} of the scenes") in text
    points = high["above_best"].lstrip("+")
    assert f"finds {points} points above FASTER there, and both learners fall below FASTER" in text
    assert all(s < 0 for s in high["shares"].values())
    for density, row in rows.items():
        for learner, share in row["shares"].items():
            assert f"{share:+.2f} [" in text, f"{density} / {learner}'s share {share:+.2f} is not quoted"
    assert "It has played all 50 scenes of the default's first confirmation too" in text
    bound = goals.Goals().collision_unshielded
    assert float(low["collisions_off"]) <= bound < float(middle["collisions_off"]) <= float(high["collisions_off"])
    assert (f"The planner's column, on all 50 scenes: at low density it meets the collision goal unshielded "
            f"({low['collisions_off']}) and returns {low['above_scripted']} over the teacher; at middle density "
            f"({middle['collisions_off']}) and high ({high['collisions_off']}) it misses the collision goal "
            "too") in text


@pytest.mark.parametrize("layers, scenes_phrase", [("on", "of the screen's scenes"),
                                                   ("off", "of the unshielded twins")])
def test_what_the_results_page_says_of_the_budget_check_is_the_committed_cache(layers, scenes_phrase):
    """docs/results.md quotes the planner's finished budget checks (results/ceiling.json), with the safety layers on
    and off: every scene played, each density's change in mean return at twice the horizon, and that it passes.
    When the cache or a budget changes, fix that sentence."""
    rows = [r for r in ceiling.budget_check(ceiling.read_ceiling(ROOT / ceiling.CACHE)) if r["layers"] == layers]
    text = " ".join((ROOT / "docs" / "results.md").read_text(encoding="utf-8").split())
    assert f"on all {rows[0]['of']} {scenes_phrase} at each density" in text
    assert all(r["scenes"] == r["of"] and r["passes"] for r in rows), "the check is not complete and passing"
    low, middle, high = (f"{r['change']:+.1%}" for r in rows)
    assert (f"moved the mean return by {low} (low), {middle} (middle) and {high} (high), all below "
            f"{ceiling.TOLERANCE:.0%}") in text
