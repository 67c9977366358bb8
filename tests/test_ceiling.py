"""The ceiling (platoon.ceiling): the planner's episodes cached one by one and resumed, the budget check and the
headroom share against hand computation, and bad caches."""
import json

import numpy as np
import pytest

from platoon import ceiling
from platoon.evaluation import play
from platoon.planner import PlannerBudget, planner_policy
from platoon.runs import RunFileError
from platoon.scenes import DEFAULT_ENV_CONFIG, unshielded

SHORT = {**DEFAULT_ENV_CONFIG, "duration": 3}  # 3 decisions: a planner episode in about a second
CHEAP = PlannerBudget(horizon=2)


def test_each_episode_is_saved_and_a_second_call_plays_none(tmp_path):
    """Oracle: `evaluation.play` of the planner in this process, episode by episode."""
    path = tmp_path / "ceiling.json"
    groups = [("low", SHORT, CHEAP, (200, 201)), ("high", SHORT, CHEAP, (200,))]
    assert ceiling.play_ceiling(groups, path, workers=2, progress=False) == 3
    before = path.read_bytes()
    assert ceiling.play_ceiling(groups, path, workers=2, progress=False) == 0 and path.read_bytes() == before
    cache = ceiling.read_ceiling(path)
    for density, seeds in (("low", (200, 201)), ("high", (200,))):
        oracle = play(planner_policy(CHEAP), density, seeds, SHORT)
        saved = cache[ceiling.scene_key(density, SHORT, CHEAP)]
        assert [saved[str(s)]["return"] for s in seeds] == [r["return"] for r in oracle]
    summary = ceiling.planner_summary(cache, "low", SHORT, [201, 202, 200], CHEAP)
    assert summary["seeds"] == [201, 200] and summary["episodes"] == 2  # the played ones, in the asked order
    assert ceiling.planner_summary(cache, "low", SHORT, [300], CHEAP) is None
    assert ceiling.planner_summary(cache, "low", SHORT, [200], PlannerBudget(horizon=3)) is None  # another budget


def test_an_interrupted_run_keeps_the_episodes_it_finished(tmp_path, monkeypatch):
    """A crash after the first episode (here: the job stream raises) leaves that episode on disk, and the next call
    plays only the other one."""
    from platoon import sweep

    path, real = tmp_path / "ceiling.json", sweep.play_all

    def crashing(jobs, workers=None, progress=True):
        stream = real(jobs, 1, progress)
        yield next(stream)
        raise KeyboardInterrupt

    monkeypatch.setattr(ceiling, "play_all", crashing)
    groups = [("low", SHORT, CHEAP, (200, 201))]
    with pytest.raises(KeyboardInterrupt):
        ceiling.play_ceiling(groups, path, progress=False)
    assert list(ceiling.read_ceiling(path)[ceiling.scene_key("low", SHORT, CHEAP)]) == ["200"]
    monkeypatch.setattr(ceiling, "play_all", real)
    assert ceiling.play_ceiling(groups, path, workers=1, progress=False) == 1


def test_groups_grow_scene_by_scene(tmp_path, monkeypatch):
    """Every group's first scene before any group's second: a run stopped early still has every group."""
    jobs = []
    monkeypatch.setattr(ceiling, "play_all", lambda todo, workers, progress: jobs.extend(todo) or iter(()))
    groups = [("low", SHORT, CHEAP, (1, 2, 3)), ("high", SHORT, CHEAP, (1, 2))]
    ceiling.play_ceiling(groups, tmp_path / "ceiling.json", progress=False)
    assert [(j.density, j.seeds) for j in jobs] == [("low", (1,)), ("high", (1,)), ("low", (2,)), ("high", (2,)),
                                                    ("low", (3,))]
    assert jobs[0].policy == "planner" and jobs[0].config == {"horizon": 2, "avs": 1, "bases": ["scripted", "FASTER"]}


def cached(density, returns, budget=PlannerBudget(), env_config=DEFAULT_ENV_CONFIG):
    return {ceiling.scene_key(density, env_config, budget): {str(s): {"return": r} for s, r in returns.items()}}


def test_a_cached_row_has_every_field_a_summary_reads():
    """Oracle: the fields of a row `evaluation.play` writes are exactly ROW_FIELDS."""
    assert set(play(planner_policy(CHEAP), "low", [200], SHORT)[0]) == set(ceiling.ROW_FIELDS)


def test_the_budget_check_by_hand():
    """Layers on, low: 100 -> 101 on the two scenes both have (the third is only at the budget): +1%, passes;
    middle: 50 -> 45, -10%, fails; high: nothing played. Unshielded, low: 80 -> 78 at the three-base budget, -2.5%,
    fails; high: -20 -> -10, a rise of half the mean's size, +50%; the two-base budget's unshielded episodes are
    not the check's."""
    budget, off = PlannerBudget(), ceiling.unshielded_budget()
    twin = unshielded(DEFAULT_ENV_CONFIG)
    cache = {**cached("low", {200: 90.0, 201: 110.0, 202: 0.0}), **cached("low", {200: 92.0, 201: 110.0},
                                                                        budget.doubled()),
             **cached("middle", {200: 50.0}), **cached("middle", {200: 45.0}, budget.doubled()),
             **cached("low", {200: 80.0}, off, twin), **cached("low", {200: 78.0}, off.doubled(), twin),
             **cached("middle", {200: 1.0}, budget, twin), **cached("middle", {200: 9.0}, budget.doubled(), twin),
             **cached("high", {200: -20.0}, off, twin), **cached("high", {200: -10.0}, off.doubled(), twin)}
    rows = {(r["layers"], r["density"]): r for r in ceiling.budget_check(cache, budget)}
    assert list(rows) == [(layers, d) for layers in ("on", "off") for d in ("low", "middle", "high")]
    on = {d: rows[("on", d)] for d in ("low", "middle", "high")}
    assert on["low"]["scenes"] == 2 and on["low"]["mean"] == 100.0 and on["low"]["doubled"] == 101.0
    assert on["low"]["change"] == pytest.approx(0.01) and on["low"]["passes"]
    assert on["middle"]["change"] == pytest.approx(-0.1) and on["middle"]["passes"] is False
    assert on["high"]["scenes"] == 0 and on["high"]["passes"] is None
    assert rows[("off", "low")]["change"] == pytest.approx(-0.025) and rows[("off", "low")]["passes"] is False
    assert rows[("off", "middle")]["scenes"] == 0  # played at the layers-on budget: not the twin's check
    assert rows[("off", "high")]["change"] == pytest.approx(0.5) and rows[("off", "high")]["passes"] is False
    text = ceiling.format_budget_check(list(rows.values()), budget)
    assert "| on | low | 2 of 20 | 100.0 | 101.0 | +1.0% | yes |" in text
    assert "| on | middle | 1 of 20 | 50.0 | 45.0 | -10.0% | no |" in text
    assert "| on | high | 0 of 20 |" in text and "below 2%" in text
    assert "| off | low | 1 of 20 | 80.0 | 78.0 | -2.5% | no |" in text and str(off) in text


def test_the_check_plays_both_budgets_and_their_doubles():
    """Oracle: the check's groups by hand, the layers on at the budget and at horizon 40, unshielded with SLOWER
    as a third base at both, every density, the screen's scenes."""
    twin, three = unshielded(DEFAULT_ENV_CONFIG), ("scripted", "FASTER", "SLOWER")
    want = {(d, json.dumps(c, sort_keys=True), h, b) for c, b in ((DEFAULT_ENV_CONFIG, ("scripted", "FASTER")),
                                                                  (twin, three))
            for d in ("low", "middle", "high") for h in (20, 40)}
    groups = ceiling.check_groups()
    assert {(d, json.dumps(c, sort_keys=True), b.horizon, b.bases) for d, c, b, _ in groups} == want
    assert len(groups) == 12 and all(seeds == tuple(range(200, 220)) for *_, seeds in groups)


def evaluation(returns: dict) -> dict:
    return {"seeds": list(returns), "returns": list(returns.values()), "mean_return": float(np.mean(list(
        returns.values())))}


def test_the_headroom_share_by_hand():
    """On the planner's scenes 1 and 2 (scene 3 it has not played, and its wild values must not count): C = 15,
    P = 35; seed A's mean 25 -> share 0.5, seed B's 20 -> 0.25; mean 0.375, and the t interval with 1 degree of
    freedom: 0.375 ± 12.706 * 0.17678 / √2 = 0.375 ± 1.588."""
    constant = evaluation({1: 10.0, 2: 20.0, 3: -1000.0})
    planner = {"seeds": [1, 2], "returns": [30.0, 40.0], "mean_return": 35.0}
    learner = [evaluation({1: 20.0, 2: 30.0, 3: 1000.0}), evaluation({1: 15.0, 2: 25.0, 3: 0.0})]
    mean, low, high = ceiling.headroom(learner, planner, constant)
    assert mean == pytest.approx(0.375) and high - mean == pytest.approx(1.588, abs=1e-3)
    assert mean - low == pytest.approx(high - mean)
    assert ceiling.headroom(learner, {**planner, "returns": [10.0, 20.0]}, constant) is None  # P = C: no headroom


def test_the_ceiling_table_says_how_many_scenes_and_how_far_above_the_references():
    """By hand: planner 35 on scenes 1-2; best constant (FASTER) 15 and scripted 30 there: +20.0 and +5.0."""
    refs = {"low": {"constant:FASTER": evaluation({1: 10.0, 2: 20.0}), "constant:IDLE": evaluation({1: 0.0, 2: 0.0}),
                    "scripted": evaluation({1: 25.0, 2: 35.0})}}
    planner = {"seeds": [1, 2], "returns": [30.0, 40.0], "mean_return": 35.0, "collision_rate": 0.0, "episodes": 2}
    learners = {"low / MADQN": [evaluation({1: 20.0, 2: 30.0}), evaluation({1: 15.0, 2: 25.0})]}
    text = ceiling.format_ceiling(learners, refs, {"low": planner}, {"low": {**planner, "mean_return": 33.0,
                                                                          "collision_rate": 0.5}}, 50)
    assert ("| low | 2 of 50 | 35.0 | 33.0 (2 scenes) | 0.00 (0.50) | +20.0 (constant:FASTER) | +5.0 | "
            "MADQN +0.38 [-1.21, +1.96] |") in text
    assert "| low | 0 of 50 |" in ceiling.format_ceiling(learners, refs, {"low": None}, {}, 50)


@pytest.mark.parametrize("content", ['{"k": {"200": {"return": "high"}}}', '{"k": [1, 2]}', "{not json",
                                     '{"k": {"200": {"return": 1.0}}}'])
def test_a_crafted_cache_is_one_line_and_left_as_it_is(tmp_path, content):
    path = tmp_path / "ceiling.json"
    path.write_text(content)
    with pytest.raises(RunFileError) as err:
        ceiling.play_ceiling([("low", SHORT, CHEAP, (200,))], path, progress=False)
    assert "ceiling.json" in str(err.value) and "\n" not in str(err.value)
    assert path.read_text() == content


def test_the_command_plays_the_check_and_a_presets_rows(monkeypatch, tmp_path, capsys):
    """`python -m platoon ceiling`: the budget check's 12 groups (3 densities x the budget and its double, on the
    screen's scenes and on their unshielded twins) and the preset's 6 (3 densities x shielded and unshielded, on
    its held-out scenes); --only picks one half."""
    from platoon.__main__ import main

    seen = []
    monkeypatch.setattr(ceiling, "play_ceiling", lambda groups, path, workers=None: seen.append(groups) or 0)
    monkeypatch.setattr(ceiling, "CACHE", tmp_path / "ceiling.json")
    assert main(["ceiling", "--presets", "default"]) == 0
    groups = seen[0]
    assert len(groups) == 18
    check, rows = groups[:12], groups[12:]
    h = PlannerBudget().horizon
    assert {(d, b.horizon, c.get("safety_supervisor")) for d, c, b, _ in check} == {
        (d, k, on) for d in ("low", "middle", "high") for k in (h, 2 * h) for on in (True, False)}
    assert all(s == tuple(range(200, 220)) for *_, s in check)
    assert all(s == tuple(range(400, 450)) for *_, s in rows)  # the default's confirmation after the safety screen
    assert sorted(c.get("safety_supervisor", False) for _, c, _, _ in rows) == [False] * 3 + [True] * 3
    # the layers on: the budget; off: every AV on SLOWER as one more base
    assert {c.get("safety_supervisor"): b.bases for _, c, b, _ in rows} == {
        True: ("scripted", "FASTER"), False: ("scripted", "FASTER", "SLOWER")}
    assert "The planner's budget check" in capsys.readouterr().out
    assert main(["ceiling", "--only", "check"]) == 0 and len(seen[1]) == 12
    # the paper's scene has no safety layer: it is its own unshielded twin, 3 groups
    assert main(["ceiling", "--only", "rows", "--presets", "paper"]) == 0 and len(seen[2]) == 3
    assert json.dumps(seen[2][0][1], sort_keys=True) != json.dumps(rows[0][1], sort_keys=True)
    assert main(["ceiling"]) == 0 and len(seen[3]) == 12 + 6 + 3  # the two confirmations' reports
    # a confirmation's scenes before its runs exist: the preset's scene, other env seeds
    assert main(["ceiling", "--only", "rows", "--presets", "default", "--scenes", "400-402"]) == 0
    assert [g[:3] for g in seen[4]] == [g[:3] for g in rows] and all(s == (400, 401, 402) for *_, s in seen[4])
    with pytest.raises(SystemExit):
        main(["ceiling", "--presets", "default,nope"])
    assert "unknown preset ['nope']; valid: default, paper" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["ceiling", "--only", "check", "--scenes", "400-402"])
    assert "--only check plays no rows" in capsys.readouterr().err and len(seen) == 5


def test_the_unshielded_row_is_read_at_the_budget_it_was_played_with():
    """A cache with one unshielded episode at the two-base budget (a crash) and another at the three-base one: the
    report's unshielded planner row reads the three-base episode (by hand: return 150, no crash), the shielded row
    the budget's own."""
    from platoon import compare
    from platoon.scenes import unshielded

    off = unshielded(DEFAULT_ENV_CONFIG)
    row = lambda ret, crashed: {field: 0 for field in ceiling.ROW_FIELDS} | {  # noqa: E731
        "seed": 400, "return": ret, "crashed": crashed, "steps": 100}
    cache = {ceiling.scene_key("low", off, PlannerBudget()): {"400": row(-15.0, True)},
             ceiling.scene_key("low", off, PlannerBudget(bases=("scripted", "FASTER", "SLOWER"))): {
                 "400": row(150.0, False)},
             ceiling.scene_key("low", DEFAULT_ENV_CONFIG, PlannerBudget()): {"400": row(200.0, False)}}

    class Runs:
        scenes = (400,)

    planners, planners_off = compare.the_planner([Runs()], {"low": {"env_config": DEFAULT_ENV_CONFIG}},
                                                 {"low": {"env_config": off}}, cache)
    assert planners["low"]["mean_return"] == 200.0
    assert planners_off["low"]["mean_return"] == 150.0 and planners_off["low"]["collision_rate"] == 0.0
    assert ceiling.unshielded_budget(PlannerBudget(bases=("SLOWER",))).bases == ("SLOWER",)  # no base twice
