"""The agent's side of intrinsic motivation (thesis chapter 4, DESIGN §6), no ROS.

An :class:`IntrinsicSource` turns a batch of transitions into ``(r_im, r_aug, scale)``
with R_aug = R_ex + C·R_im (eq. 4.1), C = ``scale``·``decay``^epoch (§4.1). On-policy
agents ask once per rollout, off-policy agents once per algorithm update (thesis option 1,
§4.3). :class:`LocalIntrinsic` computes in-process; ``rl_agent.intrinsic_ros.RosIntrinsic``
asks the IM node and gets the same numbers for the same seed. A request
(:meth:`IntrinsicSource.request`) may be answered later (:meth:`PendingRewards.result`):
the IM node computes while the agent goes on, which the off-policy agents use to hide the
round trip (docs/off_policy.md).
"""
from typing import Protocol, Tuple, runtime_checkable

import numpy as np

from intrinsic_reward.methods import METHODS, IntrinsicRewarder, scale_at
from rl_agent.finite import require_finite

INTRINSIC_CHOICES = ("none",) + METHODS


@runtime_checkable
class IntrinsicSource(Protocol):
    """What an agent asks of its source of intrinsic rewards."""

    method: str

    def set_epoch(self, epoch: int) -> None:
        """The epoch C is decayed to."""

    def augment(self, obs, actions, next_obs, r_ex) -> Tuple[np.ndarray, np.ndarray, float]:
        """(r_im, r_aug, C) for one batch of transitions."""

    def request(self, obs, actions, next_obs, r_ex) -> "PendingRewards":
        """Ask for one batch's (r_im, r_aug, C) now; the answer comes by ``result()``. The
        model learns from the batches in the order they are requested."""

    def state_dict(self) -> dict:
        """The source's learnt state for a checkpoint ({} when it lives elsewhere)."""

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""


class PendingRewards(Protocol):
    def result(self) -> Tuple[np.ndarray, np.ndarray, float]:
        """(r_im, r_aug, C) of the requested batch (waits for it if need be)."""


class ReadyRewards:
    """An answer computed at the request."""

    def __init__(self, answer):
        self.answer = answer

    def result(self):
        return self.answer


class ScheduledSource:
    """The part every source shares: the method, C and its decay, the current epoch;
    :meth:`augment` is a request answered at once."""

    def __init__(self, method, obs_size, act_size, seed=0, scale=0.5, decay=1.0,
                 normalise=False):
        self.method, self.obs_size, self.act_size = method, obs_size, act_size
        self.seed, self.base_scale, self.decay = int(seed), float(scale), float(decay)
        self.normalise = bool(normalise)
        self.epoch = 0

    def set_epoch(self, epoch):
        self.epoch = int(epoch)

    @property
    def scale(self):
        return scale_at(self.base_scale, self.decay, self.epoch)

    def augment(self, obs, actions, next_obs, r_ex):
        return self.request(obs, actions, next_obs, r_ex).result()

    @staticmethod
    def checked(source, r_im, r_aug, scale):
        """(r_im, r_aug, C), once both are usable numbers (``rl_agent.finite``)."""
        require_finite(f"{source}: r_im", r_im)
        require_finite(f"{source}: r_aug", r_aug)
        return r_im, r_aug, scale


class LocalIntrinsic(ScheduledSource):
    """R_im computed in this process."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rewarder = IntrinsicRewarder(self.method, self.obs_size, self.act_size,
                                          seed=self.seed, normalise=self.normalise)

    def request(self, obs, actions, next_obs, r_ex):
        scale = self.scale
        r_im, r_aug = self.rewarder(obs, actions, next_obs, r_ex, scale)
        return ReadyRewards(self.checked(f"intrinsic model ({self.method})", r_im, r_aug,
                                         scale))

    def state_dict(self):
        return self.rewarder.state_dict()

    def load_state_dict(self, state):
        self.rewarder.load_state_dict(state)
