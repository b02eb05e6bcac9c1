"""MLP construction shared by the intrinsic-reward models and, downstream, rl_agent's
networks (DESIGN §1: cartpole_sim ← intrinsic_reward ← rl_agent, so it lives here), and
the diagonal-Gaussian log-density both sides use. :data:`ACTIVATIONS` is the one list of
activation names (configs are validated against it); each comes with its derivative, for
:meth:`MLP.backward`."""
import math

import torch
from torch import nn

HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

# name: (module, g ↦ g ⊙ σ'(z) from the activation's input z and output h): torch's own
# backward kernels, so the numbers are autograd's (one fused operation each)
_aten = torch.ops.aten
_ACTIVATION_TABLE = {
    "ReLU": (nn.ReLU, lambda g, z, h: _aten.threshold_backward(g, h, 0.0)),
    "Tanh": (nn.Tanh, lambda g, z, h: _aten.tanh_backward(g, h)),
    "Hardtanh": (nn.Hardtanh, lambda g, z, h: _aten.hardtanh_backward(g, z, -1.0, 1.0)),
    "LeakyReLU": (nn.LeakyReLU, lambda g, z, h: _aten.leaky_relu_backward(g, z, 0.01, False)),
    "ELU": (nn.ELU, lambda g, z, h: _aten.elu_backward(g, 1.0, 1.0, 1.0, False, z)),
    "Sigmoid": (nn.Sigmoid, lambda g, z, h: _aten.sigmoid_backward(g, h)),
}
ACTIVATIONS = {name: module for name, (module, _) in _ACTIVATION_TABLE.items()}
_CHAIN = {module: chain for module, chain in _ACTIVATION_TABLE.values()}


class MLP(nn.Sequential):
    """An ``nn.Sequential`` of Linear layers and :data:`ACTIVATIONS` with two shortcuts for
    small, frequent updates, where per-call overhead, not arithmetic, is the cost
    (docs/benchmarks.md): ``forward`` calls each layer's ``forward`` directly (no module
    call and hook check per layer), and :meth:`backward` is the chain rule written out,
    without autograd's graph. Same numbers (to float rounding) and state dict."""

    def forward(self, x):
        for layer in self._modules.values():
            x = layer.forward(x)
        return x

    def forward_keeping(self, x):
        """The output and every layer's input (what :meth:`backward` needs). Both are for
        code under ``torch.no_grad()`` (an update written out needs no graph)."""
        kept = [x]
        for layer in self._modules.values():
            x = layer.forward(x)
            kept.append(x)
        return x, kept

    def backward(self, kept, grad_out, parameters=True, input_grad=False):
        """From ∂L/∂y (``grad_out``) and :meth:`forward_keeping`'s ``kept``: the list of
        ∂L/∂θ in ``self.parameters()`` order (``parameters``), and ∂L/∂x (``input_grad``).
        Backwards through each layer: Linear y = x Wᵀ + b gives ∂L/∂W = gᵀ x, ∂L/∂b = Σ_rows g,
        g ← g W; an activation h = σ(z) gives g ← g ⊙ σ'(z)."""
        grads, g = [], grad_out
        layers = list(self._modules.values())
        for i in range(len(layers) - 1, -1, -1):
            layer = layers[i]
            if isinstance(layer, nn.Linear):
                if parameters:
                    grads += [g.sum(0), g.t().mm(kept[i])]
                if i > 0 or input_grad:
                    g = g.mm(layer.weight)
            else:
                g = _CHAIN[type(layer)](g, kept[i], kept[i + 1])
        return grads[::-1] if parameters else None, g if input_grad else None


def mlp(sizes, activation, output_activation=None):
    """Linear layers of ``sizes`` with ``activation`` (a config name) between them."""
    layers = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    if output_activation is not None:
        layers.append(ACTIVATIONS[output_activation]())
    return MLP(*layers)


def gaussian_log_prob(x, mean, log_std):
    """log N(x; μ, diag σ²) summed over the last dimension."""
    return standardised_log_prob((x - mean) * torch.exp(-log_std), log_std)


def standardised_log_prob(z, log_std):
    """The same from z = (x − μ)/σ: −½ Σ z² − Σ log σ − (d/2) log 2π (few tensor operations:
    it runs on every model and policy update)."""
    return -0.5 * (z * z).sum(-1) - log_std.sum(-1) - z.shape[-1] * HALF_LOG_2PI
