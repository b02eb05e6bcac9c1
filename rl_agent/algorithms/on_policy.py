"""The shared part of TRPO and PPO (thesis §3.2.3–3.2.4), no ROS.

One epoch: roll out ``episodes_per_update`` whole episodes, compute GAE advantages
(eq. 3.16–3.17, bootstrapping only on time-limit truncation), update the policy (the
algorithm's own step), then fit the value function ``train_v_iters`` times on the
λ-returns with an L2 penalty ``l2_reg``.
"""
import time

import numpy as np
import torch

from rl_agent.algorithms.advantages import gae
from intrinsic_reward.nets import gaussian_log_prob
from rl_agent.algorithms.networks import GaussianPolicy, ValueFunction
from rl_agent.algorithms.rollout import collect_episodes
from rl_agent.finite import require_finite, require_finite_statistics
from rl_agent.trainer import EpochResult


class ValueLearner:
    """V_φ(s) with its optimiser, fitted on value targets (thesis §3.2.3, GAE)."""

    def __init__(self, config, obs_size):
        self.config = config
        self.net = ValueFunction(obs_size, config["critic_shape"], config["activation_critic"])
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config["l_rate_critic"])

    def advantages(self, rollout, rewards):
        """GAE advantages and value targets of ``rewards`` (eq. 3.16–3.17)."""
        with torch.no_grad():
            values = self.net(torch.as_tensor(rollout.obs, dtype=torch.float32)).numpy()
            next_values = self.net(torch.as_tensor(rollout.next_obs,
                                                   dtype=torch.float32)).numpy()
        return gae(rewards, values, next_values, rollout.terminated, rollout.episode_end,
                   self.config["gamma"], self.config["lambda_"])

    def fit(self, obs, returns):
        """``train_v_iters`` full-batch steps on MSE(V(s), Â + V) + l2_reg · Σ w²."""
        returns = torch.as_tensor(returns, dtype=torch.float32)
        for _ in range(self.config["train_v_iters"]):
            self.optimizer.zero_grad()
            loss = ((self.net(obs) - returns) ** 2).mean()
            penalty = sum((p ** 2).sum() for name, p in self.net.named_parameters()
                          if name.endswith("weight"))
            (loss + self.config["l2_reg"] * penalty).backward()
            self.optimizer.step()
        return float(loss.detach())

    def state_dict(self):
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state):
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])


class OnPolicyAgent:
    """Gaussian policy, value function(s), and everything of an epoch but the policy step.

    ``intrinsic`` (an rl_agent.intrinsic source, or None) augments the rollout's rewards
    once per epoch (eq. 4.1). With ``separate_intrinsic_value`` (beyond the thesis: its
    proposal of §3.3.3) R_ex and R_im get their own value functions and GAE, and the
    advantages are combined at the end, Â = Â_ex + C·Â_im.
    """

    def __init__(self, config, obs_size, act_size, seed=0, intrinsic=None,
                 separate_intrinsic_value=False):
        self.config = config
        self.generator = torch.Generator().manual_seed(int(seed))
        torch.manual_seed(int(seed))          # network initialisation
        self.policy = GaussianPolicy(obs_size, act_size, config["actor_shape"],
                                     config["activation_actor"], config["init_log_std"])
        self.value = ValueLearner(config, obs_size)
        self.intrinsic = intrinsic
        self.value_im = ValueLearner(config, obs_size) if separate_intrinsic_value else None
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
        intrinsic, statistics = None, {}
        if self.intrinsic is not None:       # one request per rollout
            intrinsic = self.intrinsic.augment(rollout.obs, rollout.actions, rollout.next_obs,
                                               rollout.rewards)
            statistics = {"r_im_mean": float(np.mean(intrinsic[0])),
                          "intrinsic_scale": intrinsic[2]}
        augmented = time.perf_counter()
        statistics.update(self.update(rollout, intrinsic))
        return EpochResult(rollout.episode_returns, rollout.episode_shadow_returns,
                           rollout.episode_lengths, rollout.samples,
                           sample_time=collected - start,
                           update_time=time.perf_counter() - augmented,
                           intrinsic_time=augmented - collected, statistics=statistics)

    # -- learning -------------------------------------------------------------------------
    def advantages(self, rollout, intrinsic=None):
        """Â and the value targets of each value function, from the extrinsic rewards or,
        given ``intrinsic`` = (r_im, r_aug, C), from R_aug (or Â_ex + C·Â_im)."""
        if intrinsic is None:
            advantages, returns = self.value.advantages(rollout, rollout.rewards)
            return advantages, [(self.value, returns)]
        r_im, r_aug, scale = intrinsic
        if self.value_im is None:
            advantages, returns = self.value.advantages(rollout, r_aug)
            return advantages, [(self.value, returns)]
        adv_ex, returns_ex = self.value.advantages(rollout, rollout.rewards)
        adv_im, returns_im = self.value_im.advantages(rollout, r_im)
        return adv_ex + scale * adv_im, [(self.value, returns_ex), (self.value_im, returns_im)]

    def update(self, rollout, intrinsic=None):
        """One epoch's update from a rollout; returns the update's statistics."""
        advantages, targets = self.advantages(rollout, intrinsic)
        require_finite("advantages", advantages)
        obs = torch.as_tensor(rollout.obs, dtype=torch.float32)
        actions = torch.as_tensor(rollout.actions, dtype=torch.float32)
        old_log_probs = torch.as_tensor(rollout.log_probs, dtype=torch.float32)
        # Â ← (Â − mean Â) / (std Â + 1e-8) over the whole epoch's batch, once, before any
        # policy step: every PPO mini-batch and every TRPO line-search step sees the same
        # advantages, and the step size does not depend on the reward's scale (R_aug's
        # included). Not per mini-batch, which would give each its own zero mean.
        normalised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        statistics = self.update_policy(obs, actions, old_log_probs,
                                        torch.as_tensor(normalised, dtype=torch.float32))
        losses = [learner.fit(obs, returns) for learner, returns in targets]
        statistics["value_loss"] = losses[0]
        if len(losses) > 1:
            statistics["value_loss_im"] = losses[1]
        statistics["policy_std"] = float(torch.exp(self.policy.log_std.detach()).mean())
        require_finite_statistics("policy and value update", statistics)
        return statistics

    def update_policy(self, obs, actions, old_log_probs, advantages):
        raise NotImplementedError

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self):
        """Plain tensors only, so ``torch.load(..., weights_only=True)`` reads it back."""
        state = {"policy": self.policy.state_dict(), "value": self.value.state_dict(),
                 "generator": self.generator.get_state(), **self.extra_state()}
        if self.value_im is not None:
            state["value_im"] = self.value_im.state_dict()
        if self.intrinsic is not None:
            state["intrinsic"] = self.intrinsic.state_dict()
        return state

    def load_state_dict(self, state):
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        self.generator.set_state(state["generator"])
        if self.value_im is not None:
            self.value_im.load_state_dict(state["value_im"])
        if self.intrinsic is not None and "intrinsic" in state:
            self.intrinsic.load_state_dict(state["intrinsic"])
        self.load_extra_state(state)

    def extra_state(self):
        return {}

    def load_extra_state(self, state):
        pass
