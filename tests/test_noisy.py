"""Tests of platoon/noisy.py against the math of Eq. 2-4 and of Fortunato et al. 2018 §3.2 (numpy oracle)."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from platoon.noisy import DEFAULTS, NoisyLinear, mean_abs_sigma, reset_noise

P, Q = 7, 3  # in_features != out_features, so that a √q in place of √p shows


def gen(seed=123):
    return torch.Generator().manual_seed(seed)


def sign_sqrt(x):
    """f(x) = sgn(x) √|x|, in numpy."""
    return np.sign(x) * np.sqrt(np.abs(x))


# --- factorised noise, Eq. 3-4 ------------------------------------------------------------------------------

def test_factorised_noise_is_outer_product_of_f_eps_out_and_f_eps_in():
    layer = NoisyLinear(P, Q)
    layer.reset_noise(gen(5))
    g = gen(5)
    eps_in = torch.randn(P, generator=g).numpy().astype(np.float64)   # drawn first (documented order)
    eps_out = torch.randn(Q, generator=g).numpy().astype(np.float64)  # drawn second
    expected_w = np.array([[sign_sqrt(eps_out[k]) * sign_sqrt(eps_in[j]) for j in range(P)]
                           for k in range(Q)])  # ε_w[k, j] = f(ε_out[k]) f(ε_in[j])
    np.testing.assert_allclose(layer.weight_epsilon.numpy(), expected_w, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(layer.bias_epsilon.numpy(), sign_sqrt(eps_out), rtol=1e-6, atol=1e-7)


def test_factorised_noise_is_rank_one_with_bias_as_its_output_factor():
    # independent of draw order: ε_w[k, j] / ε_b[k] = f(ε_in[j]) is the same in every row k
    layer = NoisyLinear(20, 9)
    layer.reset_noise(gen(1))
    w, b = layer.weight_epsilon.double().numpy(), layer.bias_epsilon.double().numpy()
    assert np.linalg.matrix_rank(w, tol=1e-5 * np.abs(w).max()) == 1  # float32 round-off
    rows = w / b[:, None]  # (q, p), every row equals f(ε_in)
    np.testing.assert_allclose(rows, np.broadcast_to(rows[0], rows.shape), rtol=1e-5)
    # sgn(ε_w[k, j]) = sgn(ε_out[k]) sgn(ε_in[j])
    np.testing.assert_array_equal(np.sign(w), np.sign(b)[:, None] * np.sign(rows[0])[None, :])


def test_independent_noise_is_one_gaussian_per_weight_and_bias():
    layer = NoisyLinear(P, Q, factorised=False)
    layer.reset_noise(gen(9))
    g = gen(9)
    np.testing.assert_array_equal(layer.weight_epsilon.numpy(), torch.randn(Q, P, generator=g).numpy())
    np.testing.assert_array_equal(layer.bias_epsilon.numpy(), torch.randn(Q, generator=g).numpy())
    assert np.linalg.matrix_rank(layer.weight_epsilon.double().numpy()) == Q  # full rank, not factorised


def noise_samples(factorised, draws, p=8, q=8):
    layer = NoisyLinear(p, q, factorised=factorised)
    g = gen(2024)
    w, b = [], []
    for _ in range(draws):
        layer.reset_noise(g)
        w.append(layer.weight_epsilon.double().numpy().ravel())
        b.append(layer.bias_epsilon.double().numpy())
    return np.concatenate(w), np.concatenate(b)


def test_factorised_noise_statistics():
    w, b = noise_samples(True, 4000)
    # a, b ~ N(0,1): E[f(a)f(b)] = 0, Var = E[f(a)^2] E[f(b)^2] = E|a| E|b| = (√(2/π))^2 = 2/π
    assert abs(w.mean()) < 0.02
    assert w.var() == pytest.approx(2 / math.pi, abs=0.03)
    # ε_b = f(a): Var = E|a| = √(2/π)
    assert abs(b.mean()) < 0.03
    assert b.var() == pytest.approx(math.sqrt(2 / math.pi), abs=0.03)


def test_independent_noise_statistics():
    w, b = noise_samples(False, 4000)
    assert abs(w.mean()) < 0.01 and w.var() == pytest.approx(1.0, abs=0.02)
    assert abs(b.mean()) < 0.03 and b.var() == pytest.approx(1.0, abs=0.05)


# --- initialisation, Fortunato et al. 2018 §3.2 -------------------------------------------------------------

def check_uniform(x, bound):
    x = x.detach().double().numpy().ravel()
    assert x.min() >= -bound and x.max() <= bound
    assert x.min() < -0.9 * bound and x.max() > 0.9 * bound  # fills the interval
    assert x.var() == pytest.approx(bound ** 2 / 3, rel=0.2)  # Var of U[-c, c] = c^2 / 3


def test_factorised_initialisation():
    torch.manual_seed(0)
    p, q = 100, 300
    layer = NoisyLinear(p, q)
    check_uniform(layer.weight_mu, 1 / math.sqrt(p))
    check_uniform(layer.bias_mu, 1 / math.sqrt(p))
    # σ_w = σ_b = σ0/√p with σ0 = 0.5 and p = in_features for the bias too: 0.5 / 10 = 0.05
    assert torch.all(layer.weight_sigma == 0.05) and torch.all(layer.bias_sigma == 0.05)
    assert torch.allclose(NoisyLinear(P, Q, sigma0=2.0).bias_sigma, torch.full((Q,), 2.0 / math.sqrt(P)))
    assert NoisyLinear(4, 2, sigma0=np.float32(1.0)).weight_sigma[0, 0].item() == 0.5  # any real number, 1/√4
    assert NoisyLinear(4, 2, sigma0=0).weight_sigma.abs().sum().item() == 0  # σ0 = 0: no noise


def test_independent_initialisation():
    torch.manual_seed(0)
    p, q = 75, 300
    layer = NoisyLinear(p, q, factorised=False)
    check_uniform(layer.weight_mu, 0.2)  # √(3/75) = 0.2
    check_uniform(layer.bias_mu, 0.2)
    assert torch.allclose(layer.weight_sigma, torch.tensor(0.017)) and torch.allclose(layer.bias_sigma,
                                                                                      torch.tensor(0.017))
    assert DEFAULTS.sigma_independent == 0.017 and DEFAULTS.sigma0_factorised == 0.5
    assert torch.all(NoisyLinear(p, q, sigma0=0.1, factorised=False).weight_sigma == torch.tensor(0.1))


def test_parameters_and_buffers():
    layer = NoisyLinear(P, Q)
    assert {n: tuple(t.shape) for n, t in layer.named_parameters()} == {
        "weight_mu": (Q, P), "weight_sigma": (Q, P), "bias_mu": (Q,), "bias_sigma": (Q,)}
    assert {n: tuple(t.shape) for n, t in layer.named_buffers()} == {
        "weight_epsilon": (Q, P), "bias_epsilon": (Q,)}
    assert "weight_epsilon" in layer.state_dict()


# --- forward, Eq. 2-3 ---------------------------------------------------------------------------------------

def as_np(t):
    return t.detach().double().numpy()


@pytest.mark.parametrize("factorised", [True, False])
def test_train_forward_uses_mu_plus_sigma_times_epsilon(factorised):
    layer = NoisyLinear(P, Q, sigma0=0.8, factorised=factorised)
    layer.reset_noise(gen(3))
    x = torch.randn(6, P)
    w = as_np(layer.weight_mu) + as_np(layer.weight_sigma) * as_np(layer.weight_epsilon)
    b = as_np(layer.bias_mu) + as_np(layer.bias_sigma) * as_np(layer.bias_epsilon)
    np.testing.assert_allclose(as_np(layer(x)), as_np(x) @ w.T + b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(as_np(layer(x)), as_np(F.linear(
        x, layer.weight_mu + layer.weight_sigma * layer.weight_epsilon, layer.bias_mu + layer.bias_sigma *
        layer.bias_epsilon)), rtol=1e-6, atol=1e-6)
    assert not np.allclose(as_np(layer(x)), as_np(x) @ as_np(layer.weight_mu).T + as_np(layer.bias_mu))


def test_eval_forward_is_the_mean_network():
    layer = NoisyLinear(P, Q, sigma0=0.8).eval()
    x = torch.randn(2, 5, P)  # any leading dims
    y = layer(x)
    assert y.shape == (2, 5, Q)
    expected = as_np(x) @ as_np(layer.weight_mu).T + as_np(layer.bias_mu)
    np.testing.assert_allclose(as_np(y), expected, rtol=1e-5, atol=1e-6)
    assert torch.equal(y, F.linear(x, layer.weight_mu, layer.bias_mu))
    layer.reset_noise()
    assert torch.equal(layer(x), y)  # noise does not matter in eval mode


def test_gradient_reaches_sigma():
    layer = NoisyLinear(P, Q)
    x = torch.randn(4, P)
    layer(x).sum().backward()
    # d/dσ_w[k, j] Σ_n y[n, k] = ε_w[k, j] Σ_n x[n, j];  d/dσ_b[k] = N ε_b[k]
    expected_w = as_np(layer.weight_epsilon) * as_np(x).sum(0)[None, :]
    np.testing.assert_allclose(as_np(layer.weight_sigma.grad), expected_w, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(as_np(layer.bias_sigma.grad), 4 * as_np(layer.bias_epsilon), rtol=1e-6)
    assert np.abs(as_np(layer.weight_sigma.grad)).sum() > 0


def test_no_gradient_to_sigma_in_eval_mode():
    layer = NoisyLinear(P, Q).eval()
    layer(torch.randn(4, P)).sum().backward()
    assert layer.weight_sigma.grad is None and layer.bias_sigma.grad is None
    assert layer.weight_mu.grad is not None


# --- resampling and the module-level helpers ----------------------------------------------------------------

@pytest.mark.parametrize("factorised", [True, False])
def test_reset_noise_changes_buffers_and_is_reproducible(factorised):
    layer = NoisyLinear(P, Q, factorised=factorised)
    before = layer.weight_epsilon.clone(), layer.bias_epsilon.clone()
    layer.reset_noise()
    assert not torch.equal(layer.weight_epsilon, before[0]) and not torch.equal(layer.bias_epsilon, before[1])
    layer.reset_noise(gen(7))
    first = layer.weight_epsilon.clone()
    layer.reset_noise(gen(7))
    assert torch.equal(layer.weight_epsilon, first)
    assert not torch.equal(layer.weight_epsilon, before[0])


def test_module_reset_noise_reaches_every_noisy_layer():
    net = nn.Sequential(NoisyLinear(4, 8), nn.ReLU(), nn.Sequential(NoisyLinear(8, 2), nn.Linear(2, 2)))
    before = [m.weight_epsilon.clone() for m in (net[0], net[2][0])]
    assert reset_noise(net) == 2
    for old, m in zip(before, (net[0], net[2][0])):
        assert not torch.equal(old, m.weight_epsilon)
    assert reset_noise(nn.Linear(2, 2)) == 0


def test_mean_abs_sigma_over_all_entries():
    net = nn.Sequential(NoisyLinear(4, 3), nn.ReLU(), NoisyLinear(16, 2))
    # σ = 0.5/√4 = 0.25 on 3·4 + 3 = 15 entries, 0.5/√16 = 0.125 on 2·16 + 2 = 34 entries
    assert mean_abs_sigma(net) == pytest.approx((15 * 0.25 + 34 * 0.125) / 49)
    with torch.no_grad():
        net[0].weight_sigma.fill_(-1.0)  # |σ|: a negative σ counts by its size
        net[0].bias_sigma.zero_()
    assert mean_abs_sigma(net) == pytest.approx((12 * 1.0 + 34 * 0.125) / 49)


# --- bad input ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("size", [0, -3, 2.5, True, "4", None])
def test_bad_sizes(size):
    with pytest.raises(ValueError, match="in_features must be a positive int"):
        NoisyLinear(size, 3)
    with pytest.raises(ValueError, match="out_features must be a positive int"):
        NoisyLinear(3, size)


@pytest.mark.parametrize("sigma0", [-0.1, float("nan"), float("inf"), "0.5", True, torch.tensor(0.5)])
def test_bad_sigma0(sigma0):
    with pytest.raises(ValueError, match="sigma0 must be a finite number >= 0"):
        NoisyLinear(3, 3, sigma0=sigma0)


def test_bad_factorised():
    with pytest.raises(TypeError, match="factorised must be True or False"):
        NoisyLinear(3, 3, factorised="yes")


def test_bad_forward_input():
    layer = NoisyLinear(P, Q)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 7\), got \(2, 6\)"):
        layer(torch.zeros(2, 6))
    with pytest.raises(ValueError, match="shape"):
        layer(torch.tensor(1.0))
    with pytest.raises(TypeError, match="torch.Tensor"):
        layer(np.zeros((2, P), dtype=np.float32))


def test_bad_helper_input():
    with pytest.raises(TypeError, match="torch.nn.Module"):
        reset_noise([NoisyLinear(2, 2)])
    with pytest.raises(ValueError, match="NoisyLinear layers"):
        mean_abs_sigma(nn.Linear(2, 2))
