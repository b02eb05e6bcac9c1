"""Experience replay (thesis §3.2.1) shared by DQN and DDPG, no ROS.

A preallocated ring of the last ``capacity`` transitions (s, a, r, s', terminated,
truncated), NumPy arrays written in place: once full, the oldest row is overwritten.
Termination and truncation are kept apart because only a true end (an absorbing state,
thesis §3.2.2) stops bootstrapping in eq. 3.6 / 3.8; a time-limit end does not.
Sampling is uniform with replacement, drawn from the caller's ``torch.Generator`` so the
agent's one seeded generator fixes every draw (and is checkpointed with it).
"""
from dataclasses import dataclass

import numpy as np
import torch

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")


@dataclass
class Batch:
    """Sampled transitions as tensors (float32; DQN's actions are int64 indices)."""

    obs: torch.Tensor          # (B, obs)
    actions: torch.Tensor      # (B, *action_shape)
    rewards: torch.Tensor      # (B,) extrinsic, summed over the action repeat
    next_obs: torch.Tensor     # (B, obs)
    terminated: torch.Tensor   # (B,) 1.0 where s' is a true end: no bootstrap
    truncated: torch.Tensor    # (B,) 1.0 where the time limit cut the episode: bootstrap
    indices: torch.Tensor      # (B,) rows of the buffer they came from


class ReplayBuffer:
    def __init__(self, capacity, obs_size, action_shape=(), action_dtype=np.float32):
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, obs_size), dtype=np.float32)
        self.actions = np.zeros((self.capacity, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, obs_size), dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)
        self.truncated = np.zeros(self.capacity, dtype=np.float32)
        self.position = 0          # next row to write
        self.size = 0              # rows holding data

    def __len__(self):
        return self.size

    def add(self, obs, actions, rewards, next_obs, terminated, truncated):
        """Append k transitions (arrays with a leading axis k), wrapping around; of more
        than ``capacity`` at once, the last ``capacity`` are kept."""
        k = len(rewards)
        keep = slice(max(0, k - self.capacity), k)
        rows = (self.position + np.arange(k)[keep]) % self.capacity
        for name, values in zip(FIELDS, (obs, actions, rewards, next_obs, terminated,
                                         truncated)):
            getattr(self, name)[rows] = np.asarray(values)[keep]
        self.position = int((self.position + k) % self.capacity)
        self.size = min(self.size + k, self.capacity)

    def sample(self, batch_size, generator):
        """``batch_size`` transitions drawn uniformly, with replacement, from the filled rows."""
        indices = torch.randint(self.size, (batch_size,), generator=generator)
        rows = indices.numpy()
        return Batch(*(torch.from_numpy(getattr(self, name)[rows]) for name in FIELDS),
                     indices=indices)

    # -- checkpoints: the filled rows as tensors, plus the write position -------------------
    def state_dict(self):
        state = {name: torch.from_numpy(getattr(self, name)[:self.size].copy())
                 for name in FIELDS}
        state["position_size"] = torch.tensor([self.position, self.size])
        return state

    def load_state_dict(self, state):
        self.position, self.size = (int(v) for v in state["position_size"])
        if self.size > self.capacity:
            raise ValueError(f"checkpoint holds {self.size} transitions, more than this "
                             f"buffer's capacity {self.capacity}")
        for name in FIELDS:
            getattr(self, name)[:self.size] = state[name].numpy()
