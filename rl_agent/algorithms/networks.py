"""The on-policy algorithms' networks: the Gaussian policy, value functions, flat
parameter vectors (no ROS). MLPs come from ``intrinsic_reward.nets``."""
import torch
from torch import nn

from intrinsic_reward.nets import gaussian_log_prob, mlp


class GaussianPolicy(nn.Module):
    """π(a|s) = N(μ_θ(s), diag σ²) with a learned, state-independent log σ."""

    def __init__(self, obs_size, act_size, hidden, activation, init_log_std=0.0):
        super().__init__()
        self.mean = mlp([obs_size, *hidden, act_size], activation)
        self.log_std = nn.Parameter(torch.full((act_size,), float(init_log_std)))

    def forward(self, obs):
        """(μ, log σ) broadcast to the batch."""
        mean = self.mean(obs)
        return mean, self.log_std.expand_as(mean)

    def log_prob(self, obs, actions):
        mean, log_std = self(obs)
        return gaussian_log_prob(actions, mean, log_std)


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new):
    """KL(N_old ‖ N_new) per sample for diagonal Gaussians, summed over dimensions:
    log σ_new/σ_old + (σ_old² + (μ_old − μ_new)²) / (2 σ_new²) − ½."""
    var_old, var_new = torch.exp(2.0 * log_std_old), torch.exp(2.0 * log_std_new)
    return (log_std_new - log_std_old + (var_old + (mean_old - mean_new) ** 2) / (2.0 * var_new)
            - 0.5).sum(-1)


class ValueFunction(nn.Module):
    """V_φ(s), a scalar per state."""

    def __init__(self, obs_size, hidden, activation):
        super().__init__()
        self.net = mlp([obs_size, *hidden, 1], activation)

    def forward(self, obs):
        return self.net(obs).squeeze(-1)


def flat_parameters(module):
    return torch.cat([p.data.reshape(-1) for p in module.parameters()])


def set_flat_parameters(module, flat):
    offset = 0
    for p in module.parameters():
        p.data.copy_(flat[offset:offset + p.numel()].view_as(p))
        offset += p.numel()


def flat_grad(output, module, **kwargs):
    """∂output/∂θ of every parameter of ``module``, as one flat vector."""
    grads = torch.autograd.grad(output, list(module.parameters()), **kwargs)
    return torch.cat([g.reshape(-1) for g in grads])
