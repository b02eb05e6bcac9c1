"""The shared part of DQN and DDPG (thesis §3.2.1–3.2.2, DESIGN §6), no ROS.

One epoch = one episode on each of the N plants of a :class:`cartpole_sim.tasks.VecTaskEnv`,
run side by side: every step makes one batched policy call for all N, steps the plants
whose episode is still running (``active``), stores their transitions in the replay
buffer, and advances the step counter. A plant whose episode has ended idles until the
last one ends (its plant is not commanded; its results are ignored). A plant that stops
answering (``info["lost"]``: a crashed sim) loses its episode: the step that got no
answer is never stored, the episode is not counted, and a new one starts on that plant
once it is back. Its transitions stored before the loss stay: each is a true
(s, a, r, s') of the plant, only the episode's end never came.

Counting: ``steps`` counts agent steps (transitions stored) over all plants and all
epochs. The k transitions of one batched step are stored first; then the counter
advances k times, one step at a time, and at every multiple of ``steps_between_updates``
it makes one update (a minibatch of ``batch_size`` uniform samples, once the buffer
holds that many), then calls :meth:`OffPolicyAgent.after_step` (DQN: hard target copy
every ``steps_between_frozen_network_updates`` steps). N plants therefore change the
wall time, not the number of updates per sample.

The reward an update learns from comes from ONE place, :meth:`update_rewards`: the
batch's extrinsic rewards, or with an ``intrinsic`` source (rl_agent.intrinsic) R_aug =
R_ex + C·R_im of the sampled batch (eq. 4.1; thesis option 1, rewards computed per
algorithm update). Its time is reported as ``intrinsic_time``. With a source, each
update's batch is drawn (and its rewards requested) right after the previous update, so
the IM node computes them while the plants step instead of the agent waiting for a round
trip; the first update of an epoch draws its own, and a batch still prepared when the
epoch ends is answered and left unused (an epoch leaves nothing pending, so a resumed run
continues exactly). Local and ROS sources do the same, so they give the same numbers.
"""
import time

import numpy as np
import torch

from rl_agent.algorithms.replay_buffer import ReplayBuffer
from rl_agent.finite import require_finite_statistics
from rl_agent.trainer import EpochResult


class OffPolicyAgent:
    """Replay buffer, counters, the episode loop, timing and checkpoints; an algorithm
    adds :meth:`explore`, :meth:`act_deterministic`, :meth:`update` and its state."""

    def __init__(self, config, obs_size, seed, action_shape, action_dtype, intrinsic=None):
        self.config = config
        self.intrinsic = intrinsic
        self.generator = torch.Generator().manual_seed(int(seed))
        torch.manual_seed(int(seed))          # network initialisation
        self.buffer = ReplayBuffer(config["replay_storage_size"], obs_size, action_shape,
                                   action_dtype)
        self.steps = 0                        # agent steps stored, over all plants
        self.updates = 0                      # gradient updates made
        self._intrinsic_statistics = []       # (mean r_im, C) per update of this epoch
        self._prepared = None                 # (batch, pending rewards) of the next update

    # -- what an algorithm provides ---------------------------------------------------------
    def explore(self, obs):
        """Exploring actions for all N plants at once: (what the buffer stores (N, …),
        voltages (N,))."""
        raise NotImplementedError

    def act_deterministic(self, obs):
        raise NotImplementedError

    def applied_actions(self, stored):
        """Stored actions of a batch (tensor) → the voltages applied, (B, 1) float64."""
        raise NotImplementedError

    def update(self, batch, rewards):
        """One update from a sampled batch and its rewards; returns statistics {name: float}."""
        raise NotImplementedError

    def start_episodes(self, mask):
        """New episodes begin on the plants where ``mask`` is True (e.g. reset OU noise)."""

    def episodes_finished(self, count):
        """``count`` episodes ended (e.g. decay ε)."""

    def after_step(self):
        """Called once per counted step, after that step's update (if any)."""

    def epoch_statistics(self):
        return {}

    def modules(self):
        """{name: object with state_dict/load_state_dict} to checkpoint."""
        raise NotImplementedError

    # -- shared -----------------------------------------------------------------------------
    def act(self, obs):
        """Exploring voltages (N, 1)."""
        return self.explore(obs)[1][:, None]

    def request_rewards(self, batch):
        """Ask the intrinsic source for this batch's R_im (None without a source)."""
        if self.intrinsic is None:
            return None
        return self.intrinsic.request(batch.obs, self.applied_actions(batch.actions),
                                      batch.next_obs, batch.rewards)

    def update_rewards(self, batch, pending=None):
        """The rewards an update learns from: extrinsic, or R_ex + C·R_im (eq. 4.1) from the
        intrinsic source, computed on this batch (thesis option 1; ``pending``: the answer
        to :meth:`request_rewards` of this batch, if asked already)."""
        if self.intrinsic is None:
            return batch.rewards
        r_im, r_aug, scale = (pending or self.request_rewards(batch)).result()
        self._intrinsic_statistics.append((float(np.mean(r_im)), float(scale)))
        return torch.as_tensor(r_aug, dtype=torch.float32)

    def _draw(self):
        """(a sampled batch, its pending rewards), and the seconds spent asking for them."""
        batch = self.buffer.sample(self.config["batch_size"], self.generator)
        start = time.perf_counter()
        pending = self.request_rewards(batch)
        return (batch, pending), time.perf_counter() - start

    def run_epoch(self, env):
        n = env.num_envs
        active = np.ones(n, dtype=bool)
        obs = env.reset()
        self.start_episodes(active.copy())
        returns, shadow, lengths = np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.int64)
        sample_time = update_time = intrinsic_time = 0.0
        statistics, self._intrinsic_statistics = [], []
        while active.any():
            start = time.perf_counter()
            stored, voltages = self.explore(obs)
            next_obs, reward, terminated, truncated, info = env.step(voltages, active=active)
            lost = active & info["lost"]
            rows = np.flatnonzero(active & ~lost)
            self.buffer.add(obs[rows], stored[rows], reward[rows], next_obs[rows],
                            terminated[rows], truncated[rows])
            returns[rows] += reward[rows]
            shadow[rows] += info["shadow_reward"][rows]
            lengths[rows] += 1
            active &= lost | ~(terminated | truncated)
            obs = np.where(active[:, None], next_obs, obs)    # idle plants keep their last obs
            if lost.any():      # the plant stopped answering: its episode starts again
                returns[lost], shadow[lost], lengths[lost] = 0.0, 0.0, 0
                obs = np.where(lost[:, None], env.reset(mask=lost), obs)
                self.start_episodes(lost)
            learn_start = time.perf_counter()
            sample_time += learn_start - start
            intrinsic_time += self.learn(len(rows), statistics)
            update_time += time.perf_counter() - learn_start
        if self._prepared is not None:      # answered and left unused: nothing pending
            start = time.perf_counter()
            self._prepared[1].result()
            self._prepared = None
            intrinsic_time += time.perf_counter() - start
            update_time += time.perf_counter() - start
        result = EpochResult(returns, shadow, lengths, int(lengths.sum()), sample_time,
                             update_time - intrinsic_time, intrinsic_time,
                             self._statistics(statistics))
        self.episodes_finished(n)
        return result

    def learn(self, new_steps, statistics):
        """Advance the counter by ``new_steps``, updating at every multiple of
        ``steps_between_updates``; appends each update's statistics; returns the time spent in
        :meth:`update_rewards`."""
        cfg = self.config
        intrinsic = 0.0
        for _ in range(new_steps):
            self.steps += 1
            if self.steps % cfg["steps_between_updates"] == 0 and len(self.buffer) >= \
                    cfg["batch_size"]:
                if self._prepared is None:
                    self._prepared, asking = self._draw()
                    intrinsic += asking
                (batch, pending), self._prepared = self._prepared, None
                start = time.perf_counter()
                rewards = self.update_rewards(batch, pending)
                intrinsic += time.perf_counter() - start
                statistics.append(self.update(batch, rewards))
                self.updates += 1
                require_finite_statistics(f"update {self.updates}", statistics[-1])
                if self.intrinsic is not None:     # the next update's batch, asked now
                    self._prepared, asking = self._draw()
                    intrinsic += asking
            self.after_step()
        return intrinsic

    def _statistics(self, per_update):
        """Epoch statistics: means of the update statistics (left out when there was no update),
        the update count, the buffer fill and the algorithm's own."""
        out = {"updates": float(len(per_update)), "buffer_size": float(len(self.buffer))}
        for key in (per_update[0] if per_update else {}):
            out[key] = float(np.mean([f[key] for f in per_update]))
        if self._intrinsic_statistics:
            out["r_im_mean"], out["intrinsic_scale"] = np.mean(self._intrinsic_statistics, axis=0)
        out.update(self.epoch_statistics())
        return {k: float(v) for k, v in out.items()}

    # -- checkpoints: plain tensors only (torch.load(..., weights_only=True)) -------------------
    def _parts(self):
        parts = self.modules()
        if self.intrinsic is not None:
            parts["intrinsic"] = self.intrinsic
        return parts

    def state_dict(self):
        return {"buffer": self.buffer.state_dict(), "generator": self.generator.get_state(),
                "counters": torch.tensor([self.steps, self.updates]),
                **{name: part.state_dict() for name, part in self._parts().items()}}

    def load_state_dict(self, state):
        self.buffer.load_state_dict(state["buffer"])
        self.generator.set_state(state["generator"])
        self.steps, self.updates = (int(v) for v in state["counters"])
        for name, part in self._parts().items():
            if name in state or name != "intrinsic":   # a run started without one: fresh
                part.load_state_dict(state[name])
