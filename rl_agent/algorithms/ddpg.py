"""Deep Deterministic Policy Gradients (thesis §3.2.2, eq. 3.7–3.11), no ROS.

Actor μ(s|θ^μ) with a tanh output in [-1, 1], scaled linearly to ``action_space`` volts
(the task env then clips to its ±5 V); critic Q(s, a|θ^Q) on the state and the
normalised action; target copies μ', Q' dragged behind by soft updates with
τ = ``target_network_update_factor`` after every update; Ornstein–Uhlenbeck exploration
(eq. 3.20, :class:`rl_agent.algorithms.noise.OrnsteinUhlenbeck`, one process per plant, restarted at
each episode) added in the normalised units and clipped to [-1, 1]. Updates every
``steps_between_updates`` agent steps (counting: off_policy.py);
``steps_between_frozen_network_updates`` has no effect here (soft updates only).
"""
import copy

import numpy as np
import torch
from torch import nn

from intrinsic_reward.nets import mlp
from intrinsic_reward.optim import FusedAdam
from rl_agent.algorithms.noise import OrnsteinUhlenbeck
from rl_agent.algorithms.off_policy import OffPolicyAgent


def ddpg_target(rewards, next_q_target, terminated, gamma):
    """y_j = R_j if s_{j+1} is a true end, else R_j + γ Q'(s_{j+1}, μ'(s_{j+1}))   (eq. 3.8;
    a time-limit truncation still bootstraps, the absorbing-state case of §3.2.2)."""
    return rewards + gamma * (1.0 - terminated) * next_q_target


def soft_update(targets, sources, tau):
    """θ' ← τ θ + (1 − τ) θ'   (eq. 3.10 for Q', eq. 3.11 for μ'): lists of the target
    networks' tensors and of their sources', every tensor in one call."""
    with torch.no_grad():
        torch._foreach_lerp_(targets, sources, tau)


class Critic(nn.Module):
    """Q(s, a|θ^Q): the state and the (normalised) action concatenated at the input."""

    def __init__(self, obs_size, act_size, hidden, activation):
        super().__init__()
        self.act_size = act_size
        self.net = mlp([obs_size + act_size, *hidden, 1], activation)

    def forward(self, obs, actions):
        return self.net(torch.cat([obs, actions], dim=1)).squeeze(1)

    def forward_keeping(self, obs, actions):
        """Q and what :meth:`backward` needs (``MLP.forward_keeping``)."""
        q, kept = self.net.forward_keeping(torch.cat([obs, actions], dim=1))
        return q.squeeze(1), kept

    def backward(self, kept, grad_q, parameters=True, action_grad=False):
        """∂L/∂θ^Q from ∂L/∂Q (``parameters``) and ∂L/∂a (``action_grad``)."""
        grads, grad_input = self.net.backward(kept, grad_q[:, None], parameters, action_grad)
        return grads, grad_input[:, -self.act_size:] if action_grad else None


class DDPG(OffPolicyAgent):
    def __init__(self, config, obs_size, act_size=1, seed=0, intrinsic=None):
        super().__init__(config, obs_size, seed, action_shape=(act_size,),
                         action_dtype=np.float32, intrinsic=intrinsic)
        hidden, activation = config["hidden_shape"], config["activation"]
        self.actor = mlp([obs_size, *hidden, act_size], activation, output_activation="Tanh")
        self.critic = Critic(obs_size, act_size, hidden, activation)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = FusedAdam(self.actor.parameters(), lr=config["l_rate_actor"])
        self.critic_optimizer = FusedAdam(self.critic.parameters(), lr=config["l_rate_critic"])
        self.targets_and_sources = (
            [*self.critic_target.parameters(), *self.actor_target.parameters()],
            [*self.critic.parameters(), *self.actor.parameters()])
        self.noise = OrnsteinUhlenbeck(0, config["ou_theta"], config["ou_sigma"])
        low, high = config["action_space"]
        self.action_centre, self.action_half_range = (high + low) / 2.0, (high - low) / 2.0

    def voltages(self, normalised):
        """[-1, 1] → ``action_space`` (linear)."""
        return self.action_centre + self.action_half_range * normalised

    @torch.no_grad()
    def mu(self, obs):
        return self.actor(torch.as_tensor(obs, dtype=torch.float32)).double()

    def explore(self, obs):
        """a = clip(μ(s) + X_OU, −1, 1) per plant; stored normalised, sent as volts."""
        noise = self.noise.sample(self.generator)[:, None]
        actions = torch.clamp(self.mu(obs) + noise, -1.0, 1.0).numpy()
        return actions, self.voltages(actions[:, 0])

    def act_deterministic(self, obs):
        """μ(s) in volts, (N, 1)."""
        return self.voltages(self.mu(obs).numpy())

    def applied_actions(self, stored):
        return self.voltages(stored.double().numpy())

    def start_episodes(self, mask):
        if len(self.noise.x) != len(mask):
            self.noise = OrnsteinUhlenbeck(len(mask), self.noise.theta, self.noise.sigma)
        self.noise.reset(mask)

    @torch.no_grad()
    def update(self, batch, rewards):
        """Critic, then actor, then both soft updates; gradients by the chain rule written
        out (``MLP.backward``: at these sizes autograd's graph costs more than the step)."""
        cfg = self.config
        n = len(rewards)
        next_q = self.critic_target(batch.next_obs, self.actor_target(batch.next_obs))
        y = ddpg_target(rewards, next_q, batch.terminated, cfg["gamma"])
        q, kept = self.critic.forward_keeping(batch.obs, batch.actions)
        critic_loss = ((y - q) ** 2).mean()                                   # eq. 3.7
        self.critic_optimizer.step(self.critic.backward(kept, (q - y) * (2.0 / n))[0])
        # eq. 3.9: ∇_θμ J = (1/N) Σ_j ∇_a Q(s_j, a)|_{a=μ(s_j)} ∇_θμ μ(s_j), descending
        # the actor loss −(1/N) Σ_j Q(s_j, μ(s_j)) with the critic just updated
        mu, actor_kept = self.actor.forward_keeping(batch.obs)
        q_mu, critic_kept = self.critic.forward_keeping(batch.obs, mu)
        actor_loss = -q_mu.mean()
        _, grad_a = self.critic.backward(critic_kept, torch.full_like(q_mu, -1.0 / n),
                                         parameters=False, action_grad=True)
        self.actor_optimizer.step(self.actor.backward(actor_kept, grad_a)[0])
        soft_update(*self.targets_and_sources, cfg["target_network_update_factor"])
        return {"critic_loss": float(critic_loss), "actor_loss": float(actor_loss),
                "q_mean": float(q.mean())}

    def modules(self):
        return {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                "critic_target": self.critic_target, "actor_optimizer": self.actor_optimizer,
                "critic_optimizer": self.critic_optimizer, "noise": self.noise}
