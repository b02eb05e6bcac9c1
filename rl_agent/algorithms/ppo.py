"""Proximal Policy Optimization, clipped variant (thesis §3.2.4, eq. 3.18), no ROS."""
import torch

from rl_agent.algorithms.on_policy import OnPolicyAgent


def clipped_surrogate(ratio, advantages, eps):
    """min(R_t(θ) Â_t, clip(R_t(θ), 1 − ε, 1 + ε) Â_t) per sample   (eq. 3.18)."""
    return torch.min(ratio * advantages, torch.clamp(ratio, 1.0 - eps, 1.0 + eps) * advantages)


class PPO(OnPolicyAgent):
    """``policy_epochs`` passes of Adam (with ``weight_decay_actor``) over shuffled
    mini-batches of ``mini_batch_size``, ascending the mean clipped surrogate."""

    def __init__(self, config, obs_size, act_size, seed=0, **options):
        super().__init__(config, obs_size, act_size, seed, **options)
        self.policy_optimizer = torch.optim.Adam(self.policy.parameters(),
                                                 lr=config["l_rate_actor"],
                                                 weight_decay=config["weight_decay_actor"])

    def update_policy(self, obs, actions, old_log_probs, advantages):
        cfg = self.config
        n = len(obs)
        clipped = 0.0
        for _ in range(cfg["policy_epochs"]):
            order = torch.randperm(n, generator=self.generator)
            for start in range(0, n, cfg["mini_batch_size"]):
                batch = order[start:start + cfg["mini_batch_size"]]
                ratio = torch.exp(self.policy.log_prob(obs[batch], actions[batch])
                                  - old_log_probs[batch])
                loss = -clipped_surrogate(ratio, advantages[batch], cfg["eps_ppo"]).mean()
                self.policy_optimizer.zero_grad()
                loss.backward()
                self.policy_optimizer.step()
                clipped += float(((ratio - 1.0).abs() > cfg["eps_ppo"]).float().sum())
        with torch.no_grad():
            # KL(π_old ‖ π_new) ≈ mean over the batch of log π_old(a|s) − log π_new(a|s):
            # the actions were drawn from π_old, so this is an unbiased Monte-Carlo estimate
            # (it can come out slightly negative for tiny steps). Reported only; PPO's
            # clip (eq. 3.18), not a KL bound, limits the step.
            approx_kl = float((old_log_probs - self.policy.log_prob(obs, actions)).mean())
        return {"kl": approx_kl, "clip_fraction": clipped / (n * cfg["policy_epochs"])}

    def extra_state(self):
        return {"policy_optimizer": self.policy_optimizer.state_dict()}

    def load_extra_state(self, state):
        self.policy_optimizer.load_state_dict(state["policy_optimizer"])
