"""The benchmarks of platoon/bench.py: they run, leave no side effects, and time variants that compute the same."""
import numpy as np
import pytest
import torch

from platoon.bench import IdentityNoisyLinear, bench_noise, format_table, time_acting, time_noise
from platoon.noisy import NoisyLinear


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
