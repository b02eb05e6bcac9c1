"""The shared part of TRPO and PPO (thesis §3.2.3–3.2.4), no ROS.

One epoch: roll out ``episodes_per_update`` whole episodes, compute GAE advantages
(eq. 3.16–3.17, bootstrapping only on time-limit truncation), update the policy (the
algorithm's own step), then fit the value function ``train_v_iters`` times on the
λ-returns with an L2 penalty ``l2_reg``.
"""
import time

import numpy as np
import torch

from rl_agent.advantages import gae
from rl_agent.networks import GaussianPolicy, ValueFunction, gaussian_log_prob
from rl_agent.rollout import collect_episodes
from rl_agent.trainer import EpochResult


class OnPolicyAgent:
    """Gaussian policy, value function, and everything of an epoch but the policy step."""

    def __init__(self, config, obs_size, act_size, seed=0):
        self.config = config
        self.generator = torch.Generator().manual_seed(int(seed))
        torch.manual_seed(int(seed))          # network initialisation
        self.policy = GaussianPolicy(obs_size, act_size, config["actor_shape"],
                                     config["activation_actor"], config["init_log_std"])
        self.value = ValueFunction(obs_size, config["critic_shape"], config["activation_critic"])
        self.value_optimizer = torch.optim.Adam(self.value.parameters(),
                                                lr=config["l_rate_critic"])
        low, high = config["action_space"]
        self.action_low, self.action_high = low, high

    # -- acting ---------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs):
        """Sampled actions (N, a) and their log-probabilities (N,), for rollouts."""
        mean, log_std = self.policy(torch.as_tensor(obs, dtype=torch.float32))
        noise = torch.randn(mean.shape, generator=self.generator)
        actions = mean + torch.exp(log_std) * noise
        log_probs = gaussian_log_prob(actions, mean, log_std)
        return np.clip(actions.numpy(), self.action_low, self.action_high), log_probs.numpy()

    @torch.no_grad()
    def act_deterministic(self, obs):
        mean, _ = self.policy(torch.as_tensor(obs, dtype=torch.float32))
        return np.clip(mean.numpy(), self.action_low, self.action_high)

    # -- one epoch (thesis §6: collect episodes_per_update episodes, then update) -----------
    def run_epoch(self, env):
        start = time.perf_counter()
        rollout = collect_episodes(env, self.act, self.config["episodes_per_update"])
        collected = time.perf_counter()
        figures = self.update(rollout)
        return EpochResult(rollout.episode_returns, rollout.episode_shadow_returns,
                           rollout.episode_lengths, rollout.samples,
                           sample_time=collected - start,
                           update_time=time.perf_counter() - collected, figures=figures)

    # -- learning -------------------------------------------------------------------------
    def advantages(self, rollout, rewards=None):
        """GAE advantages and value targets; ``rewards`` replaces the extrinsic ones (e.g.
        augmented by intrinsic motivation)."""
        with torch.no_grad():
            values = self.value(torch.as_tensor(rollout.obs, dtype=torch.float32)).numpy()
            next_values = self.value(torch.as_tensor(rollout.next_obs,
                                                     dtype=torch.float32)).numpy()
        rewards = rollout.rewards if rewards is None else rewards
        return gae(rewards, values, next_values, rollout.terminated, rollout.episode_end,
                   self.config["gamma"], self.config["lambda_"])

    def update(self, rollout, rewards=None):
        """One epoch's update from a rollout; returns the update's figures."""
        advantages, returns = self.advantages(rollout, rewards)
        obs = torch.as_tensor(rollout.obs, dtype=torch.float32)
        actions = torch.as_tensor(rollout.actions, dtype=torch.float32)
        old_log_probs = torch.as_tensor(rollout.log_probs, dtype=torch.float32)
        normalised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        figures = self.update_policy(obs, actions, old_log_probs,
                                     torch.as_tensor(normalised, dtype=torch.float32))
        figures["value_loss"] = self.fit_value(obs, torch.as_tensor(returns, dtype=torch.float32))
        figures["policy_std"] = float(torch.exp(self.policy.log_std.detach()).mean())
        return figures

    def update_policy(self, obs, actions, old_log_probs, advantages):
        raise NotImplementedError

    def fit_value(self, obs, returns):
        """``train_v_iters`` full-batch steps on MSE(V(s), Â + V) + l2_reg · Σ w²."""
        for _ in range(self.config["train_v_iters"]):
            self.value_optimizer.zero_grad()
            loss = ((self.value(obs) - returns) ** 2).mean()
            penalty = sum((p ** 2).sum() for name, p in self.value.named_parameters()
                          if name.endswith("weight"))
            (loss + self.config["l2_reg"] * penalty).backward()
            self.value_optimizer.step()
        return float(loss.detach())

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self):
        """Plain tensors only, so ``torch.load(..., weights_only=True)`` reads it back."""
        return {"policy": self.policy.state_dict(), "value": self.value.state_dict(),
                "value_optimizer": self.value_optimizer.state_dict(),
                "generator": self.generator.get_state(), **self.extra_state()}

    def load_state_dict(self, state):
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        self.value_optimizer.load_state_dict(state["value_optimizer"])
        self.generator.set_state(state["generator"])
        self.load_extra_state(state)

    def extra_state(self):
        return {}

    def load_extra_state(self, state):
        pass
