"""Worked solutions to the exercises of notebooks/01_noisy_layer.ipynb.

Each function is one exercise's answer, worked out by hand (closed forms, no sampling); tests/test_exercises.py
checks every answer against the module itself (a Monte Carlo estimate, torch's own nn.Linear, the Q-network of
step 5, a count of the random numbers actually drawn).
"""
import math

import torch
from torch import nn

from platoon.noisy import NoisyLinear


def q_network_layers(vehicles: int = 5, n_actions: int = 5) -> list[tuple[int, int]]:
    """(in_features p, out_features q) of every layer of Fig. 3's Q-network (step 5; docs/deviations.md, deviation
    14) for V observed vehicles, as exercise 3 states them and in step 5's QNetwork order: the presence (V),
    position (2V) and velocity (2V) branches of 64 units, the hidden layer 192 -> 128 and the output 128 -> 5."""
    return [(vehicles, 64), (2 * vehicles, 64), (2 * vehicles, 64), (3 * 64, 128), (128, n_actions)]


# ----- Exercise 1: σ0 = 0 -------------------------------------------------------------------------------------
def plain_linear_of(noisy: NoisyLinear) -> nn.Linear:
    """The plain layer y = w x + b (Eq. 2) that a noisy layer with σ0 = 0 equals, in training mode too.

    With σ_w = σ_b = σ0/√p = 0, Eq. 3 is (μ_w + 0 ⊙ ε_w) x + μ_b + 0 ⊙ ε_b = μ_w x + μ_b for every noise draw:
    w = μ_w, b = μ_b. (With σ0 > 0 this is only the evaluation-mode mean network.)"""
    plain = nn.Linear(noisy.in_features, noisy.out_features)
    with torch.no_grad():
        plain.weight.copy_(noisy.weight_mu)
        plain.bias.copy_(noisy.bias_mu)
    return plain


# ----- Exercise 2: the spread of one output over noise draws -----------------------------------------------------
def output_mean_and_variance(layer: NoisyLinear, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """E[y] and Var[y] over noise draws of the layer's output for one input x (p,): two (q,) tensors.

    E[y] = μ_w x + μ_b, since every ε has mean 0. The noise part of y_k:
      independent:  Σ_j σ_w[k,j] ε_w[k,j] x_j + σ_b[k] ε_b[k], all ε iid N(0, 1):
                    Var[y_k] = Σ_j σ_w[k,j]² x_j² + σ_b[k]².
      factorised:   f(ε_k) (Σ_j σ_w[k,j] f(ε_j) x_j + σ_b[k]), with E f(ε) = 0 and E f(ε)² = E|ε| = √(2/π) = c:
                    Var[y_k] = E f(ε_k)² · E(Σ_j σ_w[k,j] f(ε_j) x_j + σ_b[k])² = c (c Σ_j σ_w[k,j]² x_j² + σ_b[k]²).
    So at the same σ factorised noise is narrower: c = 0.798 on the bias, c² = 2/π = 0.637 on the weights."""
    with torch.no_grad():
        mean = layer.weight_mu @ x + layer.bias_mu
        weights = (layer.weight_sigma ** 2) @ (x ** 2)  # Σ_j σ_w[k,j]² x_j²
        bias = layer.bias_sigma ** 2
        if layer.factorised:
            c = math.sqrt(2 / math.pi)
            return mean, c * (c * weights + bias)
        return mean, weights + bias


# ----- Exercise 3: how much noise the Q-network starts with --------------------------------------------------------
def initial_mean_abs_sigma(vehicles: int = 5, sigma0: float = 0.5, n_actions: int = 5) -> float:
    """mean |σ| over every σ entry of the freshly initialised NoisyNet Q-network (what training logs).

    A layer with p inputs and q outputs has q·p + q σ entries, all σ0/√p at initialisation, so the mean is the
    entry-weighted average of σ0/√p. The 192 -> 128 layer holds 24,704 of the 27,141 entries (V = 5) at
    σ0/√192 = 0.036; the branches' few entries have a much larger σ (σ0/√5 = 0.22, σ0/√10 = 0.16) and lift the
    mean to 0.0453 for σ0 = 0.5."""
    layers = q_network_layers(vehicles, n_actions)
    entries = [q * p + q for p, q in layers]
    return sum(n * sigma0 / math.sqrt(p) for n, (p, _) in zip(entries, layers)) / sum(entries)


# ----- Exercise 4: how many random numbers one reset_noise() draws ------------------------------------------------
def gaussians_per_reset(vehicles: int = 5, factorised: bool = True, n_actions: int = 5) -> int:
    """Unit Gaussians one reset_noise() of the whole Q-network draws: p + q per layer factorised (Eq. 4-5),
    q·p + q independent. V = 5: 670 against 27,141, about 40 times fewer."""
    layers = q_network_layers(vehicles, n_actions)
    return sum(p + q if factorised else q * p + q for p, q in layers)
