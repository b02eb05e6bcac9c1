"""Classical exploration (thesis §3.3.1): ε-greedy for DQN, Ornstein–Uhlenbeck for DDPG.

Both draw from a ``torch.Generator`` passed in (the agent's one seeded generator) and keep
their state in plain tensors for checkpoints.
"""
import math

import torch


class EpsilonGreedy:
    """π_ε(s) = a random action with probability ε, else π(s)   (eq. 3.19).

    The random action is drawn uniformly from the actions *other than* the greedy one, as
    thesis figure 3.2 shows it (ε = 0.2, five actions: the greedy one 80 %, each other
    5 %), so P(greedy) = 1 − ε exactly. ε decays ε ← max(ε_min, ε · decay) once per
    finished episode (``decay`` = 1: constant, the thesis's dqnswingupRARE).
    """

    def __init__(self, epsilon, decay=1.0, minimum=0.0):
        self.epsilon, self.decay, self.minimum = float(epsilon), float(decay), float(minimum)

    def select(self, greedy, num_actions, generator):
        """Action indices (N,) from greedy indices (N,) (a LongTensor)."""
        explore = torch.rand(greedy.shape, generator=generator) < self.epsilon
        other = torch.randint(num_actions - 1, greedy.shape, generator=generator)
        other = other + (other >= greedy).long()          # skip the greedy index
        return torch.where(explore, other, greedy)

    def episodes_finished(self, count):
        self.epsilon = max(self.minimum, self.epsilon * self.decay ** count)

    def state_dict(self):
        return {"epsilon": torch.tensor(self.epsilon, dtype=torch.float64)}

    def load_state_dict(self, state):
        self.epsilon = float(state["epsilon"])


class OrnsteinUhlenbeck:
    """dX = θ (μ − X) dt + σ dB, X(0) = a   (eq. 3.20; the thesis prints σ as the drift
    factor, a typo: its text names θ as "the bias towards the mean").

    One process per plant, in the actor's normalised action units ([-1, 1] is the whole
    ``action_space``, so σ is a fraction of *half* the voltage range), advanced with the
    exact discretisation over one agent step (Δt = ``dt``, default 1):

        X_{k+1} = μ + (X_k − μ) e^{−θΔt} + σ √((1 − e^{−2θΔt}) / (2θ)) · ξ_k,  ξ_k ~ N(0, 1).

    It has the SDE's law at every step: mean μ + (a − μ) e^{−θkΔt} and stationary variance
    exactly σ²/(2θ) for any Δt (Euler–Maruyama would give σ²Δt / (1 − (1 − θΔt)²)).
    """

    def __init__(self, size, theta, sigma, mu=0.0, start=0.0, dt=1.0):
        self.theta, self.sigma, self.mu, self.start = float(theta), float(sigma), mu, start
        self.decay = math.exp(-self.theta * dt)
        self.scale = self.sigma * math.sqrt((1.0 - math.exp(-2.0 * self.theta * dt))
                                            / (2.0 * self.theta))
        self.x = torch.full((size,), float(start), dtype=torch.float64)

    def reset(self, mask=None):
        """X ← a for the processes where ``mask`` (N,) bool is True (all when None)."""
        if mask is None:
            self.x.fill_(self.start)
        else:
            self.x[torch.as_tensor(mask)] = self.start

    def sample(self, generator):
        """Advance every process one step; returns X_{k+1} (N,) float64."""
        xi = torch.randn(self.x.shape, generator=generator, dtype=torch.float64)
        self.x = self.mu + (self.x - self.mu) * self.decay + self.scale * xi
        return self.x.clone()

    @property
    def stationary_variance(self):
        return self.sigma ** 2 / (2.0 * self.theta)

    def state_dict(self):
        return {"x": self.x.clone()}

    def load_state_dict(self, state):
        self.x = state["x"].clone().to(torch.float64)
