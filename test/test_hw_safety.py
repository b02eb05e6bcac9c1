"""The bridge's safety state machine (hw_bridge.safety) and reset procedure
(hw_bridge.reset_procedure), ROS-free: every transition, with numbers that could fail;
the procedure against the fake device's model in simulated device time."""
import math

import numpy as np
import pytest

from hw_bridge.device_model import DeviceModel, PhysicsSource
from hw_bridge.reset_procedure import (ResetConfig, ResetProcedure, at_start, centring_volts,
                                       travel_problem)
from hw_bridge.safety import Limits, Safety, State, clamp

CENTRE = 0.25                       # x_raw of the track's centre in these tests


def at(x, x_dot=0.0, theta=0.0, theta_dot=0.0):
    """A raw device sample with the cart at x (centred)."""
    return (CENTRE + x, theta, x_dot, theta_dot)


def calibrated(limits=Limits(), tick=0):
    """A Safety after a successful reset at ``tick``."""
    safety = Safety(limits)
    safety.step(at(0.0), tick)
    assert safety.begin_reset() is None
    assert safety.step(at(0.0), tick + 1, 1.0) == (1.0, State.RESETTING, "")
    safety.end_reset(CENTRE)
    return safety


def test_limits_refuse_what_the_hardware_cannot_take():
    assert Limits().max_voltage == 5.0 and Limits().cmd_timeout == 0.05
    assert Limits(max_voltage=10.0).max_voltage == 10.0
    for bad in (10.01, 0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="max_voltage"):
            Limits(max_voltage=bad)
    with pytest.raises(ValueError, match="cmd_timeout"):
        Limits(cmd_timeout=0.0)
    assert Limits(cmd_timeout=0.05).command_ticks() == 25
    assert [clamp(v, 5.0) for v in (7.0, -7.0, 4.5, math.nan, math.inf, -math.inf)] == \
        [5.0, -5.0, 4.5, 0.0, 0.0, 0.0]


def test_no_command_is_obeyed_before_the_first_reset():
    safety = Safety()
    safety.command(2.0)
    decision = safety.step(at(0.0), 1)
    assert decision.volts == 0.0 and decision.state is State.NEEDS_RESET
    assert "never calibrated" in decision.reason
    assert safety.status()[0] is State.NEEDS_RESET


def test_reset_drops_older_commands_then_obeys():
    safety = calibrated(tick=10)
    assert safety.step(at(0.0), 12) == (0.0, State.OK, "")       # the old command is gone
    safety.command(2.5)
    assert safety.step(at(0.0), 13).volts == 2.5
    assert safety.counters.resets == 1 and safety.status() == (State.OK, "")


def test_watchdog_gives_0_V_after_cmd_timeout_and_counts_the_trip():
    safety = calibrated(Limits(cmd_timeout=0.01), tick=0)        # 5 ticks
    safety.step(at(0.0), 100)
    safety.command(1.5)                                           # received at tick 100
    volts = [safety.step(at(0.0), k).volts for k in range(101, 109)]
    assert volts == [1.5] * 5 + [0.0] * 3
    assert safety.counters.watchdog_trips == 1
    safety.command(-1.0)                                          # a new command revives it
    assert safety.step(at(0.0), 109).volts == -1.0
    # drops: a tick jump beyond the timeout expires it at once
    assert safety.step(at(0.0), 120).volts == 0.0
    assert safety.counters.watchdog_trips == 2


def test_clamp_and_non_finite_commands():
    safety = calibrated(Limits(max_voltage=3.0))
    for command, volts in ((7.0, 3.0), (-7.0, -3.0), (2.9, 2.9), (math.nan, 0.0),
                           (math.inf, 0.0), (-math.inf, 0.0), (1.0, 1.0)):
        safety.command(command)
        assert safety.step(at(0.0), safety.tick + 1).volts == volts, command
    assert safety.counters.nonfinite_commands == 3
    assert safety.counters.clamped_commands == 2


@pytest.mark.parametrize("x", [0.31, -0.31])
def test_soft_limit_passes_only_centre_ward_volts(x):
    safety = calibrated()
    outward, inward = math.copysign(2.0, x), -math.copysign(2.0, x)
    safety.command(outward)
    assert safety.step(at(0.30 * x / abs(x)), 5).volts == outward   # inside: passes
    decision = safety.step(at(x), 6)
    assert decision.volts == 0.0 and decision.state is State.SOFT_LIMITED
    assert "blocked" in decision.reason
    safety.command(inward)
    assert safety.step(at(x), 7) == (inward, State.SOFT_LIMITED, f"cart at {x:+.3f} m")
    assert safety.status()[0] is State.SOFT_LIMITED
    assert safety.step(at(0.2 * x), 8) == (inward, State.OK, "")
    assert safety.counters.soft_limit_hits == 1 and safety.counters.blocked_ticks == 1


@pytest.mark.parametrize("sample, words", [
    (at(0.351), "cart at +0.351 m, beyond ±0.35 m"),
    (at(-0.36), "cart at -0.360 m"),
    (at(0.0, x_dot=3.01), "cart speed +3.010 m/s beyond ±3 m/s"),
    (at(0.0, x_dot=-3.5), "cart speed -3.500 m/s"),
])
def test_hard_limits_latch_a_fault_until_a_reset(sample, words):
    safety = calibrated()
    safety.command(-1.0)
    decision = safety.step(sample, 5)
    assert decision.volts == 0.0 and decision.state is State.FAULT and words in decision.reason
    safety.command(-1.0)                        # back inside: still latched, commands ignored
    assert safety.step(at(0.0), 6) == (0.0, State.FAULT, decision.reason)
    assert safety.counters.hard_limit_faults == 1 and safety.counters.faults == 1
    assert safety.begin_reset() is None         # the reset clears the fault and drives
    assert safety.step(at(0.4), 7, 1.5).state is State.RESETTING  # position limits: its own
    safety.end_reset()
    safety.command(-1.0)
    assert safety.step(at(0.0), 8).volts == -1.0


def test_failed_reset_keeps_the_calibration_and_refuses_commands():
    safety = calibrated()
    safety.begin_reset()
    safety.end_reset(None, "centring: stuck")
    safety.command(1.0)
    decision = safety.step(at(0.0), 20)
    assert decision == (0.0, State.NEEDS_RESET, "the last reset failed: centring: stuck")
    assert safety.centre == CENTRE and safety.counters.failed_resets == 1


def test_estop_latches_from_the_next_tick_until_released_and_reset():
    safety = calibrated(tick=28)
    safety.command(2.0)
    assert safety.step(at(0.0), 30).volts == 2.0
    assert safety.engage_estop() == 30           # ticks after 30 are 0 V
    safety.command(2.0)
    assert safety.step(at(0.0), 31) == (0.0, State.ESTOPPED, "e-stop engaged")
    assert safety.begin_reset() == "e-stop engaged: release it first"
    assert safety.release_estop() == 31
    safety.command(2.0)
    decision = safety.step(at(0.0), 32)
    assert decision.volts == 0.0 and decision.state is State.NEEDS_RESET
    assert safety.begin_reset() is None
    safety.end_reset()
    safety.command(2.0)
    assert safety.step(at(0.0), 34).volts == 2.0
    assert safety.counters.estops == 1


def test_estop_aborts_a_reset_and_link_loss_voids_the_calibration():
    safety = calibrated()
    safety.begin_reset()
    safety.engage_estop()
    assert safety.step(at(0.0), 3, 1.5).state is State.ESTOPPED
    safety.release_estop()
    safety.begin_reset()
    safety.end_reset()
    safety.link_lost("no sample for 50 ms")
    safety.command(1.0)
    decision = safety.step(at(0.0), 9)
    assert decision == (0.0, State.FAULT, "link: no sample for 50 ms")
    assert safety.centre is None and safety.counters.link_faults == 1
    safety.begin_reset()
    assert safety.step(at(0.0), 10, 9.0).volts == 5.0          # procedure volts clamped too


def test_a_new_connection_voids_the_calibration():
    safety = calibrated()
    safety.connection_opened()
    safety.command(1.0)
    reason = "a new connection: call reset to calibrate"
    assert safety.step(at(0.0), 3) == (0.0, State.NEEDS_RESET, reason)
    assert safety.centre is None


def test_non_finite_sample_is_a_fault():
    safety = calibrated()
    assert safety.step((math.nan, 0.0, 0.0, 0.0), 4).state is State.FAULT


# --- the reset procedure ------------------------------------------------------------------

def run_reset(model, start, centre=None, config=ResetConfig(), limit_ticks=40_000):
    """Drive a ResetProcedure through a Safety against a DeviceModel; returns the
    procedure and the samples it saw."""
    safety = Safety()
    assert safety.begin_reset() is None
    procedure = ResetProcedure(start, centre, config)
    samples = []
    for k in range(limit_ticks):
        sample = model.sample
        samples.append(sample)
        decision = safety.step(sample, k, procedure.step(sample, k))
        assert decision.state is State.RESETTING, decision
        if procedure.finished:
            return procedure, samples
        model.command(decision.volts)
        model.tick()
    raise AssertionError(f"no end after {limit_ticks} ticks, phase {procedure.phase}")


@pytest.mark.parametrize("start, hold", [("upright", True), ("hanging", False)])
def test_reset_calibrates_centres_and_waits_for_the_start(start, hold):
    source = PhysicsSource(np.random.default_rng(3), start_x=0.1, hold_upright=hold)
    procedure, samples = run_reset(DeviceModel(source), start)
    assert procedure.failure is None
    # the encoder read 0 at x = 0.1: the centre is at x_raw = -0.1, the travel 2 × 0.407
    assert procedure.centre == pytest.approx(-0.1, abs=1e-6)
    assert procedure.travel == pytest.approx(0.814, abs=1e-6)
    x_raw, theta, x_dot, theta_dot = samples[-1]
    assert abs(x_raw - procedure.centre) <= 0.0075 and abs(x_dot) <= 0.01
    assert at_start(start, theta, theta_dot, ResetConfig())
    assert len(samples) * 0.002 >= 4.0                # two pushes of at least 2 s
    again, again_samples = run_reset(DeviceModel(source), start, centre=procedure.centre)
    assert again.failure is None and len(again_samples) < len(samples) / 2


def test_frozen_encoder_fails_the_travel_check():
    model = DeviceModel(PhysicsSource(start_x=0.0))
    model.freeze_encoders()
    procedure, samples = run_reset(model, "hanging")
    assert procedure.failure.startswith("calibration: 0.000 m between the end stops, "
                                        "expected 0.814 ± 0.05 m")
    assert len(samples) == pytest.approx(2 * 1000, abs=5)     # 2 s each side


class FrozenDevice:
    """A device whose sample never changes, whatever it is told."""

    def __init__(self, sample):
        self.sample = sample

    def command(self, volts):
        pass

    def tick(self):
        pass


def test_a_cart_that_never_stops_times_out():
    sliding = FrozenDevice((0.0, 0.0, 0.2, 0.0))
    procedure, samples = run_reset(sliding, "hanging")
    assert procedure.failure.startswith("calibration: the cart did not stop at the left end "
                                        "stop within 10 s (|ẋ| = 0.2 m/s")
    assert len(samples) == 5002                   # fails at the first tick past 10 s


def test_centring_and_start_failures_say_what_failed():
    config = ResetConfig(centre_timeout=1.0, start_timeout=0.5)
    off_centre, centred = FrozenDevice((0.05, 0.0, 0.0, 0.0)), FrozenDevice((0.0,) * 4)
    procedure, _ = run_reset(off_centre, "hanging", centre=0.0, config=config)
    assert procedure.failure.startswith("centring: the cart is +0.0500 m from the centre")
    procedure, _ = run_reset(centred, "upright", centre=0.0, config=config)
    assert procedure.failure.startswith("start: waited 0.5 s for the pole held upright and "
                                        "still (within 0.1 rad of ±π")
    assert procedure.failure.endswith("last θ = +0.000 rad, θ̇ = +0.000 rad/s")


def test_procedure_rules():
    config = ResetConfig()
    assert centring_volts(0.007, config) == 0.0
    assert centring_volts(0.01, config) == -0.4          # the minimum
    assert centring_volts(-0.05, config) == pytest.approx(0.75)
    assert centring_volts(0.3, config) == -1.5           # the calibration voltage
    assert travel_problem(-0.4, 0.41, config) is None
    assert "sign" in travel_problem(0.4, -0.4, config)
    assert at_start("hanging", 2 * math.pi + 0.01, 0.1, config)
    assert not at_start("hanging", 0.06, 0.0, config)
    assert at_start("upright", -math.pi + 0.05, 0.4, config)
    assert not at_start("upright", math.pi - 0.2, 0.0, config)
