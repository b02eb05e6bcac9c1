"""MLP construction shared by the intrinsic-reward models and, downstream, rl_agent's
networks (DESIGN §1: cartpole_sim ← intrinsic_reward ← rl_agent, so it lives here), the
diagonal-Gaussian log-density both sides use, and the Adam of every small, frequent update."""
import math

import torch
from torch import nn
from torch.optim.adam import adam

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


class FusedAdam:
    """Adam (Kingma & Ba, 2015) on a fixed list of parameters, one fused kernel per step via
    torch's functional ``torch.optim.adam.adam``: the numbers of ``torch.optim.Adam(fused=
    True)`` without the optimiser object's per-step bookkeeping, which for these networks
    costs more than the step itself (docs/benchmarks.md). For updates that are small and
    frequent: an off-policy update and an intrinsic model's. The state dict has
    torch.optim.Adam's layout, so either's checkpoint loads into the other."""

    def __init__(self, parameters, lr, betas=(0.9, 0.999), eps=1e-8):
        self.params = list(parameters)
        self.lr, self.betas, self.eps = float(lr), tuple(betas), float(eps)
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32) for _ in self.params]

    def zero_grad(self):
        for parameter in self.params:
            parameter.grad = None

    @torch.no_grad()
    def step(self):
        """One Adam step of every parameter that has a gradient (as torch.optim.Adam)."""
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        pick = lambda values: [values[i] for i in live]  # noqa: E731
        adam(pick(self.params), [self.params[i].grad for i in live], pick(self.exp_avgs),
             pick(self.exp_avg_sqs), [], pick(self.steps), fused=True, amsgrad=False,
             beta1=self.betas[0], beta2=self.betas[1], lr=self.lr, weight_decay=0.0,
             eps=self.eps, maximize=False)

    def state_dict(self):
        state = {i: {"step": step.clone(), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
                 for i, (step, m, v) in enumerate(zip(self.steps, self.exp_avgs,
                                                      self.exp_avg_sqs)) if step > 0}
        return {"state": state, "param_groups": [{
            "lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0,
            "amsgrad": False, "maximize": False, "params": list(range(len(self.params)))}]}

    def load_state_dict(self, state_dict):
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError("optimizer state is for a different set of parameters")
        for i, tensors in enumerate(zip(self.steps, self.exp_avgs, self.exp_avg_sqs)):
            saved = state_dict["state"].get(i) or state_dict["state"].get(str(i))
            for tensor, key in zip(tensors, ("step", "exp_avg", "exp_avg_sq")):
                if saved is None:        # never stepped
                    tensor.zero_()
                else:
                    tensor.copy_(saved[key])
