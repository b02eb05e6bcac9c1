"""MLP construction shared by the intrinsic-reward models and, downstream, rl_agent's
networks (DESIGN §1: cartpole_sim ← intrinsic_reward ← rl_agent, so it lives here)."""
from torch import nn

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
