"""The benchmarks of platoon/bench.py: they run, leave no side effects, and time variants that compute the same."""
from pathlib import Path

import numpy as np
import pytest
import torch

from platoon import bench, madqn
from platoon.bench import IdentityNoisyLinear, bench_noise, time_acting
from platoon.bench_noise import format_table, time_noise
from platoon.noisy import NoisyLinear, reset_noise

ROOT = Path(__file__).resolve().parents[1]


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
    for argv, message in ((["--repeats", "x"], "--repeats: must be a whole number >= 1, got 'x'"),
                          (["--repeats", "0"], "--repeats: must be a whole number >= 1, got '0'"),
                          (["--target-ms", "-1"], "target_s must be > 0 seconds")):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_info:
            bench_noise(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err



def test_time_acting_times_both_variants():
    seconds = time_acting(repeats=1, calls=3)
    assert set(seconds) == {"loop", "batched"} and all(v > 0 for v in seconds.values())


def test_acting_agent_by_agent_is_each_agent_on_its_own_sample():
    """Oracle: with σ0 = 0 both variants are the mean network's greedy actions; with noise, agent i's action is the
    argmax of the network after i + 1 resets of the layers' ε from the same generator."""
    obs = np.random.default_rng(0).random((4, 5, 5)).astype(np.float32)
    calm = madqn.QNetwork(sigma0=0.0)
    greedy = calm(torch.as_tensor(obs)).argmax(dim=1).numpy()
    assert (bench.act_agent_by_agent(calm, obs, torch.Generator().manual_seed(0)) == greedy).all()
    assert (madqn.act(calm, obs, madqn.TrainConfig(), 0, None, torch.Generator().manual_seed(0)) == greedy).all()
    net, expected, gen = madqn.QNetwork(sigma0=5.0), [], torch.Generator().manual_seed(3)
    with torch.no_grad():
        for i in range(4):
            reset_noise(net, gen)
            expected.append(int(net(torch.as_tensor(obs[i:i + 1])).argmax()))
        assert bench.act_agent_by_agent(net, obs, torch.Generator().manual_seed(3)).tolist() == expected


def test_bench_train_reports_the_loop_against_the_env_and_the_demonstrations_apart(capsys):
    assert bench.bench_train(["--preset", "paper", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "ratio loop / env alone:" in out and "before the loop: 0 demonstration episodes 0.0 s" in out
    steps = int(out.split(" env steps")[0].rsplit("= ", 1)[1])
    assert f"the same {steps} steps" in out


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


def test_bench_plain_floats_times_highway_envs_code_and_puts_ours_back(monkeypatch):
    """The highway-env side of the A/B runs highway-env's projection and neighbour search (seen by spies on them),
    the plain-float side runs none of it, and both leave the env's classes as they were."""
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road

    from platoon.bench_env import bench_plain_floats
    from platoon.vehicles import AlongXLane, PlatoonRoad

    calls = {"lane": 0, "search": 0}
    lane, search = StraightLane.local_coordinates, Road.neighbour_vehicles

    def spy_lane(self, position):
        calls["lane"] += 1
        return lane(self, position)

    def spy_search(self, vehicle, lane_index=None):
        calls["search"] += 1
        return search(self, vehicle, lane_index)

    monkeypatch.setattr(StraightLane, "local_coordinates", spy_lane)
    monkeypatch.setattr(Road, "neighbour_vehicles", spy_search)
    ours = AlongXLane.local_coordinates, PlatoonRoad.neighbour_vehicles
    assert bench_plain_floats(True, "middle", steps=5)[0] == 5 and calls == {"lane": 0, "search": 0}
    assert bench_plain_floats(False, "middle", steps=5)[0] == 5 and calls["lane"] > 100 and calls["search"] > 100
    assert (AlongXLane.local_coordinates, PlatoonRoad.neighbour_vehicles) == ours
