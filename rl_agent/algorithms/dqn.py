"""Deep Q-networks (thesis §3.2.1, eq. 3.6), no ROS.

Q(s, ·; θ) over the config's discrete voltages (``actions``), ε-greedy exploration
(eq. 3.19, :class:`rl_agent.algorithms.noise.EpsilonGreedy`), a frozen target network Q̂(·; θ⁻)
copied from Q every ``steps_between_frozen_network_updates`` agent steps, Adam on the
``criterion`` loss every ``steps_between_updates`` steps (counting: off_policy.py).
"""
import copy

import numpy as np
import torch

from intrinsic_reward.nets import mlp
from intrinsic_reward.optim import FusedAdam
from rl_agent.algorithms.noise import EpsilonGreedy
from rl_agent.algorithms.off_policy import OffPolicyAgent


def dqn_target(rewards, next_q_target, terminated, gamma, next_q_online=None):
    """y_j = R_j if s_{j+1} is a true end, else R_j + γ max_a' Q̂(s_{j+1}, a'; θ⁻)   (eq. 3.6).

    Only ``terminated`` (1.0 / 0.0) stops bootstrapping: a time-limit truncation does not
    make s_{j+1} absorbing. With ``next_q_online`` (Q(s_{j+1}, ·; θ)), Double DQN: a' is
    the online argmax, valued by the target network.
    """
    if next_q_online is None:
        next_value = next_q_target.amax(dim=1)
    else:
        best = next_q_online.argmax(dim=1, keepdim=True)
        next_value = next_q_target.gather(1, best).squeeze(1)
    return rewards + gamma * (1.0 - terminated) * next_value


def td_loss(q, y, criterion):
    """Mean of (y − Q)² (``MSE``), or of clamp(y − Q, −1, 1)² (``clipped``, §3.2.1: the
    error is clamped to [-1, 1] before squaring, so outliers give no gradient)."""
    error = y - q
    if criterion == "clipped":
        error = error.clamp(-1.0, 1.0)
    return (error ** 2).mean()


def td_loss_gradient(q, y, criterion):
    """∂L/∂Q_j of :func:`td_loss` over a batch of B: −2 (y_j − Q_j) / B, with the error
    clamped for ``clipped`` (where the clamp bites, the clamped value's slope is 0)."""
    error = y - q
    if criterion == "clipped":
        error = torch.where(error.abs() < 1.0, error, 0.0)
    return error * (-2.0 / len(q))


class DQN(OffPolicyAgent):
    def __init__(self, config, obs_size, act_size=1, seed=0, intrinsic=None):
        super().__init__(config, obs_size, seed, action_shape=(), action_dtype=np.int64,
                         intrinsic=intrinsic)
        self.voltages = np.asarray(config["actions"], dtype=np.float64)
        sizes = [obs_size, *config["hidden_shape"], len(self.voltages)]
        self.q = mlp(sizes, config["activation"])
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.optimizer = FusedAdam(self.q.parameters(), lr=config["l_rate"])
        self.exploration = EpsilonGreedy(config["epsilon"], config["epsilon_decay"],
                                         config["epsilon_min"])

    @torch.no_grad()
    def greedy(self, obs):
        return self.q(torch.as_tensor(obs, dtype=torch.float32)).argmax(dim=1)

    def explore(self, obs):
        index = self.exploration.select(self.greedy(obs), len(self.voltages), self.generator)
        index = index.numpy()
        return index, self.voltages[index]

    def act_deterministic(self, obs):
        """Greedy voltages (N, 1)."""
        return self.voltages[self.greedy(obs).numpy()][:, None]

    def applied_actions(self, stored):
        return self.voltages[stored.numpy()][:, None]

    @torch.no_grad()
    def update(self, batch, rewards):
        """One Adam step on td_loss(Q(s_j, a_j), y_j); the gradient by the chain rule written
        out (``MLP.backward``: at these sizes autograd's graph costs more than the step)."""
        cfg = self.config
        online = self.q(batch.next_obs) if cfg["double_dqn"] else None
        y = dqn_target(rewards, self.q_target(batch.next_obs), batch.terminated, cfg["gamma"],
                       online)
        taken = batch.actions[:, None]
        q_all, kept = self.q.forward_keeping(batch.obs)
        q = q_all.gather(1, taken).squeeze(1)
        grad_q_all = torch.zeros_like(q_all).scatter_(
            1, taken, td_loss_gradient(q, y, cfg["criterion"])[:, None])
        self.optimizer.step(self.q.backward(kept, grad_q_all)[0])
        return {"loss": float(td_loss(q, y, cfg["criterion"])), "q_mean": float(q.mean())}

    def after_step(self):
        """θ⁻ ← θ every ``steps_between_frozen_network_updates`` agent steps."""
        if self.steps % self.config["steps_between_frozen_network_updates"] == 0:
            self.q_target.load_state_dict(self.q.state_dict())

    def episodes_finished(self, count):
        self.exploration.episodes_finished(count)

    def epoch_statistics(self):
        return {"epsilon": self.exploration.epsilon}

    def modules(self):
        return {"q": self.q, "q_target": self.q_target, "optimizer": self.optimizer,
                "exploration": self.exploration}
