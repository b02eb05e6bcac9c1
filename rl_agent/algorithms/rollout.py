"""Whole-episode rollouts over N plants with batched inference (thesis §6.1), no ROS.

The N envs of a :class:`cartpole_sim.tasks.VecTaskEnv` (in-process plants or sims over
ROS) run episodes side by side; one policy call per step serves all of them. An env that
finishes starts the next episode while more are needed, then idles (its plant is not
stepped). Episodes are stored in the order they finish, which is deterministic. An
episode whose plant stops answering (``info["lost"]``) is dropped and started again.
"""
from dataclasses import dataclass

import numpy as np


@dataclass
class Rollout:
    """Transitions of whole episodes, concatenated, plus per-episode statistics."""

    obs: np.ndarray            # (T, obs)
    actions: np.ndarray        # (T, act), as sampled (before clipping)
    log_probs: np.ndarray      # (T,)
    rewards: np.ndarray        # (T,) extrinsic, summed over the action repeat
    next_obs: np.ndarray       # (T, obs)
    terminated: np.ndarray     # (T,) True where next_obs is a true end
    episode_end: np.ndarray    # (T,) True on each episode's last step
    episode_returns: np.ndarray
    episode_shadow_returns: np.ndarray
    episode_lengths: np.ndarray
    episode_terminated: np.ndarray

    @property
    def samples(self):
        return len(self.rewards)


def collect_episodes(env, act, num_episodes):
    """Run ``num_episodes`` whole episodes on ``env``; ``act(obs (N, d))`` returns
    ``(actions (N, a), log_probs (N,))`` for all N envs at once."""
    n = env.num_envs
    active = np.arange(n) < min(n, num_episodes)
    started = int(active.sum())
    obs = env.reset(mask=active)
    steps = [[] for _ in range(n)]          # per env: (obs, action, log_prob, reward, next_obs)
    shadow = np.zeros(n)
    finished = []                           # (steps, terminated, shadow_return)
    while active.any():
        actions, log_probs = act(obs)
        next_obs, reward, terminated, truncated, info = env.step(actions[:, 0], active=active)
        lost = active & info["lost"]
        for i in np.flatnonzero(active & ~lost):
            steps[i].append((obs[i], actions[i], log_probs[i], reward[i], next_obs[i]))
            shadow[i] += info["shadow_reward"][i]
        for i in np.flatnonzero(lost):      # its plant stopped answering: never learnt from
            steps[i], shadow[i] = [], 0.0
        done = active & ~lost & (terminated | truncated)
        for i in np.flatnonzero(done):
            finished.append((steps[i], bool(terminated[i]), shadow[i]))
            steps[i], shadow[i] = [], 0.0
        restart = done & (started + np.cumsum(done) <= num_episodes)
        started += int(restart.sum())
        restart |= lost                     # started again once the plant is back
        active &= ~done | restart
        obs = env.reset(mask=restart) if restart.any() else next_obs
    return _concatenate(finished)


def _concatenate(finished):
    columns = [np.array([s[k] for steps, _, _ in finished for s in steps]) for k in range(5)]
    obs, actions, log_probs, rewards, next_obs = columns
    lengths = np.array([len(steps) for steps, _, _ in finished])
    ends = np.cumsum(lengths) - 1
    episode_end = np.zeros(len(rewards), dtype=bool)
    episode_end[ends] = True
    episode_terminated = np.array([term for _, term, _ in finished])
    terminated = np.zeros(len(rewards), dtype=bool)
    terminated[ends] = episode_terminated
    returns = np.array([sum(s[3] for s in steps) for steps, _, _ in finished])
    return Rollout(obs, actions.reshape(len(rewards), -1), log_probs, rewards, next_obs,
                   terminated, episode_end, returns,
                   np.array([sh for _, _, sh in finished]), lengths, episode_terminated)
