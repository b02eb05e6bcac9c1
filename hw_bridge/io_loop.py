"""The bridge's I/O thread, ROS-free: it owns the device link and runs at the server's pace.

Per read: take every sample that arrived (a backlog or a burst of the server's), let the
reset procedure (while one runs) and then the safety layer see each in turn, send the
newest one's voltage (one command per read, never more commands than samples; the older
samples of a read count as drops), and hand every state to a :class:`StateSink`, each
with the voltage in force at it. Plant time k counts device samples since the first
connection; after a reconnection it goes on from the last k plus the silent time, so
an outage shows as a gap and time never goes back.

The loop sends 0 V on every way out: :meth:`DeviceLoop.stop`, a link failure, an
exception of its own (it then reconnects with back-off, the calibration void, the
safety layer latched in a fault until a reset).
"""
import math
import threading
import time
import traceback
from typing import List, Optional, Protocol, Tuple

from cartpole_sim.physics import wrap_angle
from hw_bridge.link import DEVICE_PERIOD, LinkError, measure_rate, rate_problem
from hw_bridge.reset_procedure import ResetConfig, ResetProcedure
from hw_bridge.safety import Safety, State

BACKOFF_FIRST = 0.05             # s before the first reconnection attempt
BACKOFF_MAX = 2.0                # s, the back-off doubles up to this
STOP_TIMEOUT = 2.0               # s to wait for the thread to end
RESET_MARGIN = 5.0               # s beyond the longest procedure before giving up on it


class Link(Protocol):
    """The device connection the loop owns (:class:`hw_bridge.link.DeviceLink`)."""

    connected: bool

    def connect(self) -> None:
        """Open the connection; LinkError when it fails."""

    def read_samples(self) -> List[Tuple[float, float, float, float]]:
        """Every whole sample that arrived (at least one), oldest first; LinkError on
        silence."""

    def send(self, volts: float) -> None:
        """One command; LinkError when the connection is gone."""

    def close(self, final_volts: Optional[float] = 0.0) -> None:
        """Send ``final_volts`` if still possible, then close."""

    def where(self) -> str:
        """'host:port', for messages."""


class StateSink(Protocol):
    """Where the loop's output goes (the node: joint_states and its log)."""

    def publish_state(self, tick: int, state: Tuple[float, float, float, float],
                      volts: float) -> None:
        """The state of device tick ``tick`` (x centred, θ wrapped) and the volts sent."""

    def report(self, level: str, text: str) -> None:
        """A log line: level 'info', 'warning' or 'error'."""


class RateRefused(LinkError):
    """The server's sample rate is not the 500 Hz build's."""


def published_state(sample, centre):
    """(x, θ, ẋ, θ̇) of the contract from a raw sample: x centred (raw before the
    calibration), θ wrapped to [-π, π) (0 hanging)."""
    x_raw, theta_raw, x_dot, theta_dot = sample
    return (x_raw - (centre or 0.0), wrap_angle(theta_raw), x_dot, theta_dot)


def longest_reset(config):
    """Seconds a reset may take at most: two pushes, centring, the start, a margin."""
    return (2 * config.push_timeout + config.centre_timeout + config.start_timeout
            + RESET_MARGIN)


class ResetRequest:
    """One reset asked for by the node, answered by the loop."""

    def __init__(self, start):
        self.start = start
        self.done = threading.Event()
        self.success = False
        self.message = ""
        self.procedure = None

    def answer(self, success, message):
        self.success, self.message = success, message
        self.done.set()


class LinkStats:
    """Link figures for the diagnostics: totals, and a window the reader restarts."""

    def __init__(self):
        self._lock = threading.Lock()
        self.reconnects = 0
        self.dropped = 0
        self.samples = 0
        self._window_start = time.monotonic()
        self._window_samples = 0
        self._max_gap = 0.0
        self._last_read = None

    def record(self, count, now):
        with self._lock:
            self.samples += count
            self.dropped += count - 1
            self._window_samples += count
            if self._last_read is not None:
                self._max_gap = max(self._max_gap, now - self._last_read)
            self._last_read = now

    def link_down(self):
        with self._lock:
            self._last_read = None

    def window(self, now):
        """(samples per second, largest gap between reads in s) since the last call."""
        with self._lock:
            elapsed = max(now - self._window_start, 1e-9)
            figures = (self._window_samples / elapsed, self._max_gap)
            self._window_start, self._window_samples, self._max_gap = now, 0, 0.0
            return figures


class DeviceLoop:
    """The I/O thread around one :class:`Link` (see the module docstring)."""

    def __init__(self, link: Link, safety: Safety, sink: StateSink,
                 reset_config: ResetConfig = ResetConfig()):
        self.link = link
        self.safety = safety
        self.sink = sink
        self.reset_config = reset_config
        self.stats = LinkStats()
        self.tick = 0
        self.rate_hz = None
        self.episode = 0
        self._thread = None
        self._running = threading.Event()
        self._wake = threading.Event()
        self._request: Optional[ResetRequest] = None
        self._lost_at = None
        self._volts_in_force = 0.0      # the last command sent: the server holds it
        self._lock = threading.Lock()

    # -- life -------------------------------------------------------------------------------
    def open(self):
        """Connect and check the rate (RateRefused, LinkError); 0 V is sent meanwhile."""
        self._connect_checked()
        self.safety.connection_opened()

    def _connect_checked(self):
        """Connect and measure the server's rate, at 0 V; RateRefused (closed) unless it
        is the 500 Hz build's: at configure and at every reconnection (a server model
        restarted meanwhile may be another build)."""
        self.link.connect()
        self._volts_in_force = 0.0
        try:
            self.rate_hz = measure_rate(self.link)
        except LinkError:
            self.link.close()
            raise
        problem = rate_problem(self.rate_hz)
        if problem:
            self.link.close()
            raise RateRefused(f"{self.link.where()}: {problem}")

    def start(self):
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="device-io", daemon=True)
        self._thread.start()

    def stop(self):
        """End the thread; it sends 0 V and closes the link (also when never started)."""
        self._running.clear()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(STOP_TIMEOUT)
        self.link.close(final_volts=0.0)
        self._fail_request("the bridge is shutting down")

    @property
    def connected(self):
        return self.link.connected

    # -- reset ------------------------------------------------------------------------------
    def reset(self, start):
        """Run a reset to the ``start`` (blocking, from a service thread): (success,
        message); the message is ``episode=<n> tick=<k>`` on success (the contract's)."""
        if not self.connected:
            return False, f"reset: the link to {self.link.where()} is down (reconnecting)"
        request = ResetRequest(start)
        with self._lock:
            if self._request is not None:
                return False, "reset: another reset is running"
            self._request = request
        if not request.done.wait(longest_reset(self.reset_config)):
            self._fail_request("reset: no answer from the I/O thread")
        return request.success, request.message

    def abort_reset(self, reason):
        """Stop a running reset (its caller gets ``reason``): 0 V from the next sample."""
        self._fail_request(f"reset aborted: {reason}")

    def _fail_request(self, message):
        with self._lock:
            request, self._request = self._request, None
        if request is not None:
            if request.procedure is not None:
                self.safety.end_reset(request.procedure.centre, message)
            request.answer(False, message)

    def _procedure_volts(self, sample):
        """The running procedure's wish for this sample (starting one asked for)."""
        request = self._request
        if request is None:
            return None
        if request.procedure is None:
            refusal = self.safety.begin_reset()
            if refusal:
                self._fail_request(f"reset: {refusal}")
                return None
            request.procedure = ResetProcedure(request.start, self.safety.centre,
                                               self.reset_config)
        return request.procedure.step(sample, self.tick)

    def _finish_procedure(self, decision):
        """Answer the request once its procedure ended, or when safety overruled it."""
        request = self._request
        if request is None or request.procedure is None:
            return
        procedure = request.procedure
        if decision.state is not State.RESETTING:
            self._fail_request(f"reset aborted ({procedure.phase}): {decision.state.value}"
                               f"{': ' + decision.reason if decision.reason else ''}")
        elif procedure.finished and procedure.failure:
            self._fail_request(procedure.failure)
        elif procedure.finished:
            self.safety.end_reset(procedure.centre)
            with self._lock:
                self._request = None
            self.episode += 1
            request.answer(True, f"episode={self.episode} tick={self.tick}")

    # -- the thread -------------------------------------------------------------------------
    def _run(self):
        try:
            while self._running.is_set():
                try:
                    if self.connected:
                        self._cycle()
                    else:
                        self._reconnect()
                except LinkError as error:
                    self._link_down(str(error))
                except Exception as error:       # a bug must not leave volts on the motor
                    self.link.close(final_volts=0.0)
                    self.sink.report("error", "I/O thread: " + traceback.format_exc())
                    self._link_down(f"bridge error {error!r}")
        finally:
            self.link.close(final_volts=0.0)

    def _cycle(self):
        samples = self.link.read_samples()
        self.stats.record(len(samples), time.monotonic())
        for i, sample in enumerate(samples):
            self.tick += 1
            wish = self._procedure_volts(sample)
            decision = self.safety.step(sample, self.tick, wish)
            if i == len(samples) - 1:          # the newest: its answer is sent
                self.link.send(decision.volts)
                self._volts_in_force = decision.volts
            request = self._request
            procedure = request.procedure if request is not None else None
            centre = self.safety.centre if procedure is None or procedure.centre is None \
                else procedure.centre
            self._finish_procedure(decision)
            self.sink.publish_state(self.tick, published_state(sample, centre),
                                    self._volts_in_force)

    def _link_down(self, reason):
        self.link.close(final_volts=0.0)
        self.stats.link_down()
        self._fail_request(f"reset aborted: link: {reason}")
        self.safety.link_lost(reason)
        self._lost_at = time.monotonic()
        self.sink.report("error", f"link fault: {reason}; 0 V, reconnecting; commands are "
                                  "refused until a reset")

    def _reconnect(self):
        backoff = BACKOFF_FIRST
        while self._running.is_set():
            self._wake.wait(backoff)
            if not self._running.is_set():
                return
            try:
                self._connect_checked()
            except LinkError as error:
                self._fail_request(f"reset aborted: link: {error}")   # asked meanwhile
                backoff = min(2 * backoff, BACKOFF_MAX)
                self.sink.report("error" if isinstance(error, RateRefused) else "warning",
                                 f"reconnecting: {error}; next try in {backoff:g} s")
                continue
            self.stats.reconnects += 1
            silent = time.monotonic() - (self._lost_at or time.monotonic())
            self.tick += math.ceil(silent / DEVICE_PERIOD)
            self.sink.report("info", f"reconnected to {self.link.where()} after {silent:.2f} s "
                                     "(a reset calibrates again)")
            return
