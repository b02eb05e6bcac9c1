"""The robot's safety layer as one ROS-free state machine (DESIGN §9).

Per device sample, :meth:`Safety.step` turns (the sample, the latest agent command and
its age in device ticks, the e-stop, the calibration, a reset procedure's voltage) into
the voltage sent and a :class:`State`. The rules, in the order they are checked:

1. e-stop engaged → 0 V (``e-stopped``); released, it still needs a reset;
2. a latched fault → 0 V (``fault``, with its reason) until a reset starts;
3. |ẋ| > ``max_speed`` or a non-finite sample → latch a fault;
4. a reset procedure in control → its voltage, clamped (``resetting``);
5. never calibrated, or after a fault or an e-stop → 0 V (``needs reset``);
6. |x| > ``hard_limit`` (x centred by the calibration) → latch a fault;
7. the agent's command: 0 V once older than ``cmd_timeout``, NaN/inf → 0 V, clamped to
   ``max_voltage``; beyond ``soft_limit`` only centre-ward volts pass (``soft-limited``).

Thread-safe: inputs come from ROS callbacks, :meth:`step` from the I/O thread; an input
takes effect from the next step on.
"""
import enum
import math
import threading
from dataclasses import dataclass, field
from typing import NamedTuple

from cartpole_sim.physics import SAFE_X_LIMIT
from hw_bridge.link import DEVICE_PERIOD

SOFT_LIMIT = SAFE_X_LIMIT        # m, V19's episode end: only centre-ward volts beyond it
HARD_LIMIT = 0.35                # m, a latched fault beyond it
MAX_SPEED = 3.0                  # m/s, a latched fault beyond it
DEFAULT_MAX_VOLTAGE = 5.0        # V
VOLTAGE_CEILING = 10.0           # V, the DAC's range: a larger max_voltage is refused
DEFAULT_CMD_TIMEOUT = 0.05       # s


class State(str, enum.Enum):
    OK = "ok"
    SOFT_LIMITED = "soft-limited"
    RESETTING = "resetting"
    NEEDS_RESET = "needs reset"
    FAULT = "fault"
    ESTOPPED = "e-stopped"


@dataclass(frozen=True)
class Limits:
    """The numbers of the rules; ValueError for a max_voltage outside (0, 10] V or a
    cmd_timeout that is not positive."""

    max_voltage: float = DEFAULT_MAX_VOLTAGE
    cmd_timeout: float = DEFAULT_CMD_TIMEOUT
    soft_limit: float = SOFT_LIMIT
    hard_limit: float = HARD_LIMIT
    max_speed: float = MAX_SPEED

    def __post_init__(self):
        if not 0.0 < self.max_voltage <= VOLTAGE_CEILING:
            raise ValueError(f"max_voltage {self.max_voltage!r} V outside (0, "
                             f"{VOLTAGE_CEILING:g}] V")
        if not 0.0 < self.cmd_timeout < math.inf:
            raise ValueError(f"cmd_timeout {self.cmd_timeout!r} s is not positive")

    def command_ticks(self, period=DEVICE_PERIOD):
        """Device ticks a command stays valid: cmd_timeout / period, rounded."""
        return max(1, round(self.cmd_timeout / period))


class Decision(NamedTuple):
    """What one tick sends, the state, and why (empty when there is nothing to say)."""

    volts: float
    state: State
    reason: str = ""


@dataclass
class Counters:
    """What the diagnostics report (totals since start)."""

    watchdog_trips: int = 0        # a command ran out (cmd_timeout) and 0 V took over
    nonfinite_commands: int = 0    # NaN/inf commands, answered with 0 V
    clamped_commands: int = 0      # commands beyond ±max_voltage
    soft_limit_hits: int = 0       # entries into the soft-limited zone
    blocked_ticks: int = 0         # ticks whose outward volts the soft limit stopped
    faults: int = 0                # latched faults, of any cause
    hard_limit_faults: int = 0     # of them, beyond hard_limit or max_speed
    link_faults: int = 0           # of them, the link lost
    estops: int = 0                # e-stop engagements
    resets: int = 0                # successful resets
    failed_resets: int = 0
    last_fault: str = field(default="")


def clamp(volts, limit):
    """``volts`` within ±limit; 0 V for NaN/inf."""
    if -limit <= volts <= limit:             # False for NaN
        return volts
    if not math.isfinite(volts):
        return 0.0
    return limit if volts > 0 else -limit


def outward(volts, x):
    """True when ``volts`` push the cart at ``x`` away from the centre."""
    return volts * x > 0.0


def beyond(value, limit):
    """True when |value| exceeds ``limit`` or is not a number."""
    return not abs(value) <= limit


class Safety:
    """The state machine of the module docstring."""

    def __init__(self, limits=Limits(), period=DEVICE_PERIOD):
        self.limits = limits
        self.command_ticks = limits.command_ticks(period)
        self.counters = Counters()
        self.centre = None               # x_raw of the track's centre, once calibrated
        self.tick = None                 # the last tick stepped
        self._lock = threading.RLock()   # reentrant: a signal handler may engage the e-stop
        self._command = None             # (volts, tick received) of the agent's latest
        self._expired = True             # the latest command ran out
        self._estop = False
        self._fault = ""                 # the reason of a latched fault
        self._reset_reason = "never calibrated: call reset first"
        self._resetting = False
        self._soft_limited = False

    # -- inputs -----------------------------------------------------------------------------
    def command(self, volts):
        """The agent's latest command (valid for cmd_timeout from the current tick)."""
        with self._lock:
            if not math.isfinite(volts):
                self.counters.nonfinite_commands += 1
                volts = 0.0
            elif beyond(volts, self.limits.max_voltage):
                self.counters.clamped_commands += 1
            self._command = (volts, self.tick if self.tick is not None else 0)
            self._expired = False

    def drop_command(self):
        """Forget the agent's command: 0 V from the next tick (deactivate, resets)."""
        with self._lock:
            self._command = None
            self._expired = True

    def engage_estop(self):
        """Latch the e-stop; returns the last tick decided before it (later ticks are 0 V)."""
        with self._lock:
            if not self._estop:
                self.counters.estops += 1
            self._estop = True
            self._resetting = False
            self._command = None
            self._reset_reason = "after the e-stop: reset before commands are obeyed"
            return self.tick

    def release_estop(self):
        """Release the e-stop; commands stay ignored until a successful reset."""
        with self._lock:
            self._estop = False
            return self.tick

    def link_lost(self, reason):
        """The link failed: a latched fault, and the calibration is void (a new connection
        may face a restarted server model with re-zeroed encoders)."""
        with self._lock:
            self.counters.link_faults += 1
            self._latch(f"link: {reason}")
            self.centre = None

    def connection_opened(self):
        """A new connection (configure): its encoders may be zeroed anew, so the
        calibration is void and commands wait for a reset (an e-stop or fault stays)."""
        with self._lock:
            self.centre = None
            if not self._reset_reason:
                self._reset_reason = "a new connection: call reset to calibrate"

    def begin_reset(self):
        """Let a reset procedure drive; returns why it may not (e-stop), or None."""
        with self._lock:
            if self._estop:
                return "e-stop engaged: release it first"
            self._fault = ""
            self._resetting = True
            self._command = None
            return None

    def end_reset(self, centre=None, failure=None):
        """End the procedure: its calibration's ``centre`` (x_raw, None if it found none)
        is kept; success obeys the agent's commands from now on, a failure leaves the
        plant needing a reset."""
        with self._lock:
            self._resetting = False
            self._command = None
            if centre is not None:           # a calibration holds for the connection
                self.centre = centre
            if failure is None:
                self._reset_reason = ""
                self.counters.resets += 1
            else:
                self.counters.failed_resets += 1
                self._reset_reason = f"the last reset failed: {failure}"

    # -- the rules --------------------------------------------------------------------------
    def step(self, sample, tick, procedure_volts=None):
        """The :class:`Decision` for device sample (x_raw, θ_raw, ẋ, θ̇) of ``tick``;
        ``procedure_volts`` is the reset procedure's wish while it drives."""
        with self._lock:
            self.tick = tick
            decision = self._decide(sample, tick, procedure_volts)
            self._soft_limited = decision.state is State.SOFT_LIMITED
            return decision

    def status(self):
        """(state, reason) as of the last step's inputs, for the diagnostics."""
        with self._lock:
            if self._estop:
                return State.ESTOPPED, "e-stop engaged"
            if self._fault:
                return State.FAULT, self._fault
            if self._resetting:
                return State.RESETTING, ""
            if self._reset_reason:
                return State.NEEDS_RESET, self._reset_reason
            return (State.SOFT_LIMITED if self._soft_limited else State.OK), ""

    @property
    def estopped(self):
        return self._estop

    def _decide(self, sample, tick, procedure_volts):
        x_raw, _, x_dot, _ = sample
        if self._estop:
            return Decision(0.0, State.ESTOPPED, "e-stop engaged")
        if self._fault:
            return Decision(0.0, State.FAULT, self._fault)
        if not all(math.isfinite(value) for value in sample):
            return self._latch(f"non-finite sample {sample!r}")
        if beyond(x_dot, self.limits.max_speed):
            self.counters.hard_limit_faults += 1
            return self._latch(f"cart speed {x_dot:+.3f} m/s beyond "
                               f"±{self.limits.max_speed:g} m/s")
        if self._resetting:
            volts = clamp(0.0 if procedure_volts is None else procedure_volts,
                          self.limits.max_voltage)
            return Decision(volts, State.RESETTING)
        if self._reset_reason:
            return Decision(0.0, State.NEEDS_RESET, self._reset_reason)
        x = x_raw - self.centre
        if beyond(x, self.limits.hard_limit):
            self.counters.hard_limit_faults += 1
            return self._latch(f"cart at {x:+.3f} m, beyond ±{self.limits.hard_limit:g} m")
        volts = self._agent_volts(tick)
        if not beyond(x, self.limits.soft_limit):
            return Decision(volts, State.OK)
        if not self._soft_limited:
            self.counters.soft_limit_hits += 1
        if outward(volts, x):
            self.counters.blocked_ticks += 1
            return Decision(0.0, State.SOFT_LIMITED, f"cart at {x:+.3f} m: outward "
                                                     f"{volts:+.2f} V blocked")
        return Decision(volts, State.SOFT_LIMITED, f"cart at {x:+.3f} m")

    def _agent_volts(self, tick):
        """The agent's command at ``tick``: 0 V once it is older than cmd_timeout."""
        if self._command is None:
            return 0.0
        volts, received = self._command
        if tick - received > self.command_ticks:
            if not self._expired:
                self.counters.watchdog_trips += 1
                self._expired = True
            return 0.0
        return clamp(volts, self.limits.max_voltage)

    def _latch(self, reason):
        """Latch a fault: 0 V, no agent command obeyed until a successful reset."""
        self._fault = reason
        self._resetting = False
        self._command = None
        self.counters.faults += 1
        self.counters.last_fault = reason
        self._reset_reason = f"after the fault ({reason})"
        return Decision(0.0, State.FAULT, reason)
