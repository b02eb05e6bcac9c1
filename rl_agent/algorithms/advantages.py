"""Generalized Advantage Estimation (thesis eq. 3.16–3.17), no ROS, no torch."""
import numpy as np


def gae(rewards, values, next_values, terminated, episode_end, gamma, lam):
    """Advantages Â_t and value targets Â_t + V(s_t) for concatenated episodes.

    δ_t = R_t + γ V(s_{t+1}) − V(s_t)                                  (eq. 3.16)
    Â_t = Σ_l (γλ)^l δ_{t+l}, the sum stopping at the episode's end     (eq. 3.17)

    ``next_values[t]`` is V(s_{t+1}); where ``terminated[t]`` (s_{t+1} is a true end) it is
    not used (an absorbing state is worth 0). On a time-limit truncation the last step
    bootstraps from V of the final observation. ``episode_end[t]`` marks each episode's last
    step, across which nothing propagates.
    """
    rewards, values, next_values = (np.asarray(a, dtype=np.float64)
                                    for a in (rewards, values, next_values))
    not_terminal = 1.0 - np.asarray(terminated, dtype=np.float64)
    not_end = 1.0 - np.asarray(episode_end, dtype=np.float64)
    deltas = rewards + gamma * not_terminal * next_values - values
    advantages = np.zeros_like(deltas)
    running = 0.0
    for t in range(len(deltas) - 1, -1, -1):
        running = deltas[t] + gamma * lam * not_end[t] * running
        advantages[t] = running
    return advantages, advantages + values
