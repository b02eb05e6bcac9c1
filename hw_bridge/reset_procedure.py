"""The hardware reset, ROS-free (DESIGN §9, after quanser_robots' ``cartpole_rr``):
calibrate (once per connection), centre, wait for the start ``initial_state`` asks for.

:class:`ResetProcedure` is fed one device sample per tick and answers the voltage it
wants (the safety layer still clamps it and may overrule it). Time is device time: ticks
of 2 ms, so a slow process never shortens a phase. Phases:

- calibrate: ∓1.5 V into the left, then the right end stop, each for at least 2 s and
  until |ẋ| < 1e-4 m/s (10 s timeout); the travel between them must be plausible
  (0.814 ± 0.05 m); the centre is their midpoint;
- centre: drive to |x| ≤ 7.5 mm with the cart at rest (10 s timeout);
- start: hanging, the pole at rest at the bottom; upright, the pole held upright and
  still (by a person), each for 0.25 s (``start_timeout``).

Each failure is a :class:`ResetFailed` whose message says what failed, with the numbers.
"""
import math
from dataclasses import dataclass

from cartpole_sim.physics import TRACK_HALF_WIDTH, wrap_angle
from hw_bridge.link import DEVICE_PERIOD


class ResetFailed(Exception):
    """A reset phase failed; the message says which and why."""


@dataclass(frozen=True)
class ResetConfig:
    """The numbers of the procedure (quanser_robots' where it has them)."""

    calibration_volts: float = 1.5
    min_push: float = 2.0              # s into an end stop at least
    stop_speed: float = 1e-4           # m/s: the cart is stopped by the end stop
    push_timeout: float = 10.0         # s per end stop
    travel: float = 2 * TRACK_HALF_WIDTH   # m between the end stops, 0.814
    travel_tolerance: float = 0.05     # m
    centre_tolerance: float = 0.0075   # m
    centre_rest_speed: float = 0.01    # m/s: the cart stands at the centre
    centre_gain: float = 15.0          # V/m of the centring drive
    centre_min_volts: float = 0.4      # V: enough to overcome the belt's stiction
    centre_timeout: float = 10.0       # s
    hanging_tolerance: float = 0.05    # rad from hanging (θ = 0)
    upright_tolerance: float = 0.1     # rad from upright (θ = ±π)
    rest_pole_speed: float = 0.2       # rad/s: a hanging pole at rest
    held_pole_speed: float = 0.5       # rad/s: a pole held upright by a person
    settle: float = 0.25               # s the start must hold
    start_timeout: float = 30.0        # s to wait for the start


def ticks(seconds, period=DEVICE_PERIOD):
    return int(math.ceil(seconds / period - 1e-9))


def centring_volts(x, config):
    """The centring drive at x (centred): toward 0, proportional, between the minimum
    and the calibration voltage; 0 V within the tolerance."""
    if abs(x) <= config.centre_tolerance:
        return 0.0
    size = min(max(config.centre_gain * abs(x), config.centre_min_volts),
               config.calibration_volts)
    return -math.copysign(size, x)


def at_start(start, theta, theta_dot, config):
    """True when the pole is where ``start`` (upright | hanging) wants it, and still."""
    theta = wrap_angle(theta)
    if start == "hanging":
        return abs(theta) <= config.hanging_tolerance and \
            abs(theta_dot) <= config.rest_pole_speed
    return abs(wrap_angle(theta - math.pi)) <= config.upright_tolerance and \
        abs(theta_dot) <= config.held_pole_speed


def travel_problem(left, right, config):
    """Why end stops at x_raw ``left`` and ``right`` are implausible, or None."""
    travel = right - left
    if abs(travel - config.travel) <= config.travel_tolerance:
        return None
    hint = ("the cart moved against the voltage (motor or encoder sign?)" if travel < 0
            else "the cart is blocked, the encoder is stuck or the belt slips")
    return (f"calibration: {travel:.3f} m between the end stops, expected "
            f"{config.travel:g} ± {config.travel_tolerance:g} m ({hint})")


class ResetProcedure:
    """One reset: :meth:`step` per sample until :attr:`finished`; then :attr:`failure`
    is None (success, :attr:`centre` the calibration) or the message of what failed.
    ``centre`` given: the connection is calibrated already, only centre and wait."""

    def __init__(self, start, centre=None, config=ResetConfig(), period=DEVICE_PERIOD):
        self.start = start
        self.centre = centre
        self.travel = None
        self.config = config
        self.period = period
        self.finished = False
        self.failure = None
        self.phase = "calibrate" if centre is None else "centre"
        self._sample = None
        self._tick = None
        self._steps = self._run()

    def step(self, sample, tick):
        """The voltage wanted at device sample (x_raw, θ_raw, ẋ, θ̇) of ``tick``."""
        if self.finished:
            return 0.0
        self._sample, self._tick = sample, tick
        try:
            return next(self._steps)
        except StopIteration:
            self.finished = True
        except ResetFailed as failed:
            self.finished, self.failure = True, str(failed)
        return 0.0

    def _run(self):
        if self.centre is None:
            left = yield from self._push(-self.config.calibration_volts, "left")
            right = yield from self._push(self.config.calibration_volts, "right")
            problem = travel_problem(left, right, self.config)
            if problem:
                raise ResetFailed(problem)
            self.centre, self.travel = (left + right) / 2, right - left
        self.phase = "centre"
        yield from self._centre()
        self.phase = "start"
        yield from self._wait_for_start()

    def _elapsed(self, since):
        return (self._tick - since) * self.period

    def _push(self, volts, side):
        """Drive ``volts`` into the ``side`` end stop; returns x_raw there."""
        config, since = self.config, self._tick
        while True:
            x_raw, _, x_dot, _ = self._sample
            elapsed = self._elapsed(since)
            if elapsed >= config.min_push and abs(x_dot) < config.stop_speed:
                return x_raw
            if elapsed > config.push_timeout:
                raise ResetFailed(
                    f"calibration: the cart did not stop at the {side} end stop within "
                    f"{config.push_timeout:g} s (|ẋ| = {abs(x_dot):.2g} m/s, needs < "
                    f"{config.stop_speed:g})")
            yield volts

    def _centre(self):
        config, since = self.config, self._tick
        while True:
            x_raw, _, x_dot, _ = self._sample
            x = x_raw - self.centre
            if abs(x) <= config.centre_tolerance and abs(x_dot) <= config.centre_rest_speed:
                return
            if self._elapsed(since) > config.centre_timeout:
                raise ResetFailed(
                    f"centring: the cart is {x:+.4f} m from the centre (|ẋ| = "
                    f"{abs(x_dot):.3f} m/s) after {config.centre_timeout:g} s, needs "
                    f"|x| <= {config.centre_tolerance:g} m at rest")
            yield centring_volts(x, config)

    def _wait_for_start(self):
        config, since, held_since = self.config, self._tick, None
        while True:
            _, theta, _, theta_dot = self._sample
            if not at_start(self.start, theta, theta_dot, config):
                held_since = None
            elif held_since is None:
                held_since = self._tick
            if held_since is not None and self._elapsed(held_since) >= config.settle:
                return
            if self._elapsed(since) > config.start_timeout:
                raise ResetFailed(self._start_failure(theta, theta_dot))
            yield 0.0

    def _start_failure(self, theta, theta_dot):
        config = self.config
        if self.start == "hanging":
            wanted = (f"the pole hanging at rest (|θ| <= {config.hanging_tolerance:g} rad, "
                      f"|θ̇| <= {config.rest_pole_speed:g} rad/s)")
        else:
            wanted = (f"the pole held upright and still (within "
                      f"{config.upright_tolerance:g} rad of ±π, |θ̇| <= "
                      f"{config.held_pole_speed:g} rad/s; a person holds it)")
        return (f"start: waited {config.start_timeout:g} s for {wanted}; last θ = "
                f"{wrap_angle(theta):+.3f} rad, θ̇ = {theta_dot:+.3f} rad/s")
