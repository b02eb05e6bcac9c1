"""The plant interfaces, ROS-free (DESIGN §3).

- :class:`VecPlant`: the key seam. What a task env (``tasks.VecTaskEnv``) drives: N
  cart-poles reset and advanced together. Implemented in-process
  (:class:`LocalCartpolePlant`) and over ROS by ``cartpole_sim.plant_client.RemotePlants``
  (lockstep sims); realtime sims and the hardware bridge are reached through the same
  interface.
- :class:`SimPlant`: one simulated cart-pole as a plant node runs it: plant time in ticks,
  voltage sanitising, resets from its own generator. The sim node is a ROS adapter around
  it; the hardware bridge mirrors it in front of the robot.
"""
import math
from typing import Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from cartpole_sim import physics

SCALAR_PATH_MAX_ENVS = 8   # up to this many in-process plants step on Python floats


@runtime_checkable
class VecPlant(Protocol):
    """N cart-poles driven together by a task env."""

    num_envs: int

    def reset(self, indices: Sequence[int], start: str) -> np.ndarray:
        """New episodes for plants ``indices`` from the ``start`` distribution
        (``physics.STARTS``); returns their (len, 4) initial states (x, θ, ẋ, θ̇)."""

    def advance(self, voltage, ticks: int, active: Optional[np.ndarray] = None) -> np.ndarray:
        """Hold ``voltage`` (N,) for ``ticks`` physics ticks; returns the (ticks + 1, N, 4)
        trajectory: the state before the first tick, then after every tick. ``active``
        (N,) bool may say which plants matter (the others' rows are meaningless)."""

    def lost_plants(self) -> np.ndarray:
        """(N,) bool: the plants that stopped answering in an :meth:`advance` since their
        last reset (a crashed sim, a bridge without its link). Their rows are meaningless
        and their episodes are lost; a :meth:`reset` of a lost plant waits for it to come
        back."""

    def random_state(self) -> Optional[list]:
        """The start generators' states for a checkpoint; None when they live elsewhere."""

    def set_random_state(self, states: list) -> None:
        """Restore what :meth:`random_state` returned."""


class LocalCartpolePlant(physics.CartpoleBatch):
    """N in-process cart-poles behind the plant interface the task env drives (a remote
    plant over ROS offers the same two calls): ``reset(indices, start)`` and
    ``advance(voltage, ticks)``. Plant i draws its starts from its own generator ``seed + i``."""

    def __init__(self, num_envs, seed=0, params=None):
        super().__init__(num_envs, params)
        self.rngs = [np.random.default_rng(seed + i) for i in range(num_envs)]
        self._never_lost = np.zeros(num_envs, dtype=bool)

    def reset(self, indices, start):
        """New episodes for plants ``indices``; returns their (len, 4) initial states."""
        for i in indices:
            self.set_state(physics.reset_state(self.rngs[i], start, self.params), i)
        return self.state[list(indices)]

    def advance(self, voltage, ticks, active=None):
        """Hold ``voltage`` (N,) for ``ticks`` ticks; returns the (ticks + 1, N, 4)
        trajectory: the state before the first tick, then the state after every tick.
        In-process plants all tick whatever ``active`` says (cheaper than masking). Few
        plants take the Python-float path (bit-identical, much faster at small N)."""
        trajectory = np.empty((ticks + 1, self.num_envs, 4))
        trajectory[0] = self.state
        if self.num_envs <= SCALAR_PATH_MAX_ENVS:
            voltage = np.broadcast_to(voltage, self.num_envs).tolist()
            for i, state in enumerate(trajectory[0].tolist()):
                for k in range(1, ticks + 1):
                    state = physics.cartpole_tick(*state, voltage[i], self.params)
                    trajectory[k, i] = state
            self.set_state(trajectory[-1])
            return trajectory
        for k in range(1, ticks + 1):
            self.tick(voltage)
            trajectory[k, :, 0], trajectory[k, :, 1] = self.x, self.theta
            trajectory[k, :, 2], trajectory[k, :, 3] = self.x_dot, self.theta_dot
        return trajectory

    def lost_plants(self):
        """In-process plants never stop answering."""
        return self._never_lost

    def random_state(self):
        return [rng.bit_generator.state for rng in self.rngs]

    def set_random_state(self, states):
        for rng, state in zip(self.rngs, states):
            rng.bit_generator.state = state


class SimPlant:
    """One simulated plant without ROS: state, plant time, voltage handling, resets.

    ``ticks`` is the plant-time tick count k (the stamp of :attr:`state` is k·dt).
    :meth:`command` sanitises a voltage: non-finite -> 0 V (``refused`` counts them),
    otherwise clamped to ±max_voltage. :meth:`hold` runs ticks holding a voltage."""

    def __init__(self, model="quanser_v19", pole="short", initial_state="hanging", seed=0,
                 max_voltage=5.0):
        self.params = physics.cartpole_params(model, pole)
        self.start = physics.check_choice("initial_state", initial_state, physics.STARTS)
        self.max_voltage = float(max_voltage)
        self.rng = np.random.default_rng(int(seed))
        theta = 0.0 if self.start == "hanging" else physics.wrap_angle(math.pi)
        self.state = (0.0, theta, 0.0, 0.0)
        self.ticks = 0
        self.episode = 0
        self.refused = 0

    def reseed(self, seed):
        self.rng = np.random.default_rng(int(seed))

    def reset(self):
        """New episode: one draw from the generator and V19's hidden zero-voltage tick
        (``physics.reset_state``), which counts as a tick. Returns the first state."""
        self.state = physics.reset_state(self.rng, self.start, self.params)
        self.ticks += 1
        self.episode += 1
        return self.state

    def command(self, voltage):
        """The voltage to apply for a commanded one (clamped; 0 V for NaN/inf)."""
        limit = self.max_voltage
        if -limit <= voltage <= limit:          # False for NaN
            return voltage
        if not math.isfinite(voltage):
            self.refused += 1
            return 0.0
        return limit if voltage > limit else -limit

    def hold(self, voltage, ticks, emit):
        """Run ``ticks`` physics ticks holding ``voltage`` (already sanitised), calling
        ``emit(k, x, θ, ẋ, θ̇, voltage)`` after each with the tick's plant time and state."""
        tick, params = physics.cartpole_tick, self.params
        state, k = self.state, self.ticks
        for _ in range(ticks):
            state = tick(*state, voltage, params)
            k += 1
            emit(k, *state, voltage)
        self.state, self.ticks = state, k
