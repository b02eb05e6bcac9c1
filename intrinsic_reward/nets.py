"""MLP construction shared by the intrinsic-reward models and, downstream, rl_agent's
networks (DESIGN §1: cartpole_sim ← intrinsic_reward ← rl_agent, so it lives here), and
the diagonal-Gaussian log-density both sides use. :data:`ACTIVATIONS` is the one list of
activation names (configs are validated against it)."""
import math

import torch
from torch import nn

HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

ACTIVATIONS = {"ReLU": nn.ReLU, "Tanh": nn.Tanh, "Hardtanh": nn.Hardtanh,
               "LeakyReLU": nn.LeakyReLU, "ELU": nn.ELU, "Sigmoid": nn.Sigmoid}


def mlp(sizes, activation, output_activation=None):
    """Linear layers of ``sizes`` with ``activation`` (a config name) between them."""
    layers = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    if output_activation is not None:
        layers.append(ACTIVATIONS[output_activation]())
    return nn.Sequential(*layers)


def gaussian_log_prob(x, mean, log_std):
    """log N(x; μ, diag σ²) summed over the last dimension."""
    return standardised_log_prob((x - mean) * torch.exp(-log_std), log_std)


def standardised_log_prob(z, log_std):
    """The same from z = (x − μ)/σ: −½ Σ z² − Σ log σ − (d/2) log 2π (few tensor operations:
    it runs on every model and policy update)."""
    return -0.5 * (z * z).sum(-1) - log_std.sum(-1) - z.shape[-1] * HALF_LOG_2PI
