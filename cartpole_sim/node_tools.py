"""Small helpers every quanser-im node reuses (sim, hw_bridge, agents, IM node, recorder).

- :class:`ParamSpec`, :func:`declare_parameters`, :func:`add_parameter_validation`:
  declare parameters with their valid values, validate them at start (a bad value is a
  :class:`StartupError` naming the parameter, the value and the valid values) and at
  runtime (an on-set-parameters callback that rejects bad values with that reason).
- :func:`run_node`: the whole life of a node process. ``rclpy.init`` with our own
  SIGINT/SIGTERM handling, build the node, the ``spin_once`` loop, clean shutdown (exit 0);
  a :class:`StartupError` (or bad ``--ros-args``) becomes one line on stderr and exit 2.
- :data:`STATE_QOS`, :data:`COMMAND_QOS`: the plant topics' QoS (DESIGN §3).
- State packing: ``joint_states`` messages of a cart-pole, typed (:func:`make_joint_state`,
  :func:`joint_state_values`) and as raw CDR bytes for the hot path
  (:class:`JointStateCdr`, :func:`pack_float64`, :func:`unpack_float64`); plant time from
  an integer tick count (:func:`stamp_from_tick`, :func:`tick_from_stamp`).

At import only ``rclpy.qos`` is loaded (for the QoS constants); rclpy proper and the
message packages are imported by the functions that need them.
"""
import math
import os
import signal
import struct
import sys
import tempfile
import threading
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, Optional, Tuple

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# --- plant time -----------------------------------------------------------------------------

TICKS_PER_SECOND = 500                       # physics.DT = 1/500 s
NANOSECONDS_PER_TICK = 1_000_000_000 // TICKS_PER_SECOND   # 2 000 000, exact


def stamp_from_tick(k):
    """(sec, nanosec) of plant time k·dt, exact: sec = k // 500, nanosec = (k % 500)·2e6."""
    sec, rest = divmod(k, TICKS_PER_SECOND)
    return sec, rest * NANOSECONDS_PER_TICK


def tick_from_stamp(sec, nanosec):
    """Inverse of :func:`stamp_from_tick`; ValueError when the stamp is not on a tick."""
    ticks, rest = divmod(nanosec, NANOSECONDS_PER_TICK)
    if rest or not 0 <= ticks < TICKS_PER_SECOND:
        raise ValueError(f"stamp {sec}.{nanosec:09d} is not a multiple of the 2 ms tick")
    return sec * TICKS_PER_SECOND + ticks


# --- QoS --------------------------------------------------------------------------------------

# Lockstep must never drop or reorder a message (DESIGN §3). Reliable + keep-last: a writer
# keeps its last `depth` samples until every reliable reader acknowledged them and only
# overwrites the oldest when more than `depth` are outstanding. One lockstep command makes
# the plant publish `hold_steps` states in a burst, so the state depth bounds `hold_steps`
# (the sim accepts hold_steps <= STATE_QOS_DEPTH) and readers must use the same depth.
#
# States are also TRANSIENT_LOCAL: a reader's local "matched" only says that it knows the
# writer, not that the writer knows the reader yet, and a volatile writer sends nothing to a
# reader it has not matched. With transient-local, a reader that asks for it gets the
# writer's last STATE_QOS_DEPTH states on matching, so the state a reset publishes is
# never lost to that discovery race. Such a reader may see states from before it joined:
# a client skips states older than the tick its reset's response names. Volatile readers
# (recorders, plotting tools) are compatible and get no history.
#
# Commands stay VOLATILE (a new plant must never replay old commands): the client's writer
# reporting a matched subscriber (get_subscription_count) is enough, since a reliable
# writer keeps a sample until its matched readers acknowledge it. 1000 also covers a client
# that pipelines many commands ahead (up to 1000 unprocessed ones).
STATE_QOS_DEPTH = 1000
COMMAND_QOS_DEPTH = 1000
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STATE_QOS_DEPTH,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=COMMAND_QOS_DEPTH,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)


def reset_tick(response_message):
    """The tick k of the first state of the episode a reset started, from the Trigger
    response message ``episode=<n> tick=<k>`` of a plant."""
    for field in response_message.split():
        if field.startswith("tick="):
            return int(field[5:])
    raise ValueError(f"no tick in reset response {response_message!r}")


# --- topic names --------------------------------------------------------------------------

JOINT_NAMES = ("cart", "pole")
JOINT_STATES_TOPIC = "joint_states"
CMD_VOLTAGE_TOPIC = "cmd_voltage"
RESET_SERVICE = "reset"
CMD_VOLTAGE_TYPE = "std_msgs/msg/Float64"


def normalise_namespace(namespace):
    """'/cartpole_0' from '/cartpole_0', 'cartpole_0' or '/cartpole_0/'; '/' stays '/'.
    ValueError with the rule when it is not a valid ROS namespace."""
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace
    if not isinstance(namespace, str) or not namespace.strip():
        raise ValueError("an absolute ROS namespace such as /cartpole_0")
    ns = "/" + namespace.strip().strip("/")
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as error:
        raise ValueError("an absolute ROS namespace such as /cartpole_0 "
                         f"({str(error).splitlines()[0]})") from None
    return ns


def topic_name(namespace, name):
    """Absolute topic/service name ``<namespace>/<name>`` (namespace '/' gives '/name')."""
    return namespace.rstrip("/") + "/" + name


# --- parameters ---------------------------------------------------------------------------

class StartupError(Exception):
    """A node cannot start: :func:`run_node` prints its one-line message and exits 2."""


class ParameterError(StartupError, ValueError):
    """An invalid parameter value; the message names the parameter, value and valid values."""


_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _describe_value(value):
    if isinstance(value, bool):
        return f"{str(value).lower()} (a bool)"
    if isinstance(value, int):
        return f"{value} (an integer)"
    if isinstance(value, float):
        return f"{value!r} (a number)"
    if isinstance(value, str):
        return f"{value!r} (a string)"
    if value is None:
        return "<unset>"
    return f"{list(value)!r} (a list)"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, Python type (int, float, str, bool), the valid values
    (``choices`` or an inclusive ``minimum``/``maximum``; ``exclusive_minimum`` makes the
    minimum strict), whether runtime changes are refused (``read_only``), a description.
    Float parameters accept integers (``-p max_voltage:=5``) and convert them."""

    name: str
    default: Any
    type: type
    choices: Tuple = ()
    minimum: Optional[float] = None
    maximum: Optional[float] = None
    exclusive_minimum: bool = False
    read_only: bool = False
    description: str = ""

    def valid_values(self):
        """The valid values in words, e.g. 'quanser_v19, physical' or 'an integer >= 1'."""
        if self.choices:
            return ", ".join(str(c) for c in self.choices)
        words = _TYPE_WORDS[self.type]
        if self.type is float:
            words = "a finite number"
        low = None
        if self.minimum is not None:
            low = f"{'>' if self.exclusive_minimum else '>='} {self.minimum:g}"
        if low and self.maximum is not None and not self.exclusive_minimum:
            return f"{words} from {self.minimum:g} to {self.maximum:g}"
        parts = [p for p in (low, None if self.maximum is None else f"<= {self.maximum:g}") if p]
        return f"{words} {' and '.join(parts)}" if parts else words

    def error(self, value):
        return ParameterError(f"invalid value {_describe_value(value)} for parameter "
                              f"'{self.name}'; valid values: {self.valid_values()}")

    def check(self, value):
        """The value converted to :attr:`type`; :class:`ParameterError` when it is invalid."""
        given = value
        if self.type is float and type(value) is int:
            value = float(value)
        if type(value) is not self.type:
            raise self.error(given)
        if self.type is float and not math.isfinite(value):
            raise self.error(given)
        if self.choices and value not in self.choices:
            raise self.error(given)
        if self.minimum is not None and (value <= self.minimum if self.exclusive_minimum
                                         else value < self.minimum):
            raise self.error(given)
        if self.maximum is not None and value > self.maximum:
            raise self.error(given)
        return value

    def descriptor(self):
        from rcl_interfaces.msg import ParameterDescriptor
        return ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            # Typing is ours (ParamSpec.check): it lets float parameters take integers and
            # gives every type mismatch the same one-line message as a bad value.
            dynamic_typing=True,
            additional_constraints=f"valid values: {self.valid_values()}")


def declare_parameters(node, specs: Iterable[ParamSpec]) -> Dict[str, Any]:
    """Declare every spec on ``node`` (overrides from ``--ros-args`` win over the defaults)
    and return {name: checked value}. Raises :class:`ParameterError` for the first bad one.
    Call :func:`add_parameter_validation` afterwards to keep validating at runtime."""
    values = {}
    for spec in specs:
        parameter = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        values[spec.name] = spec.check(parameter.value)
    return values


def unknown_parameter_overrides(node, specs: Iterable[ParamSpec]):
    """Names given with ``-p`` that the node does not declare (typos, mostly)."""
    known = {spec.name for spec in specs} | {"use_sim_time"}
    return sorted(name for name in getattr(node, "_parameter_overrides", {})
                  if name not in known and not name.startswith("qos_overrides."))


def add_parameter_validation(node, specs: Iterable[ParamSpec],
                             apply: Optional[Callable[[Dict[str, Any]], None]] = None):
    """Validate runtime parameter changes: an on-set callback rejects a bad value with the
    :class:`ParameterError` message as reason (read-only ones are refused by rclpy itself);
    after a successful set, ``apply({name: checked value})`` is called."""
    from rcl_interfaces.msg import SetParametersResult
    by_name = {spec.name: spec for spec in specs}

    def validate(parameters):
        for parameter in parameters:
            spec = by_name.get(parameter.name)
            if spec is None:
                continue
            if spec.read_only:
                return SetParametersResult(
                    successful=False, reason=f"parameter '{spec.name}' is read-only; set it "
                                             "at start with --ros-args -p")
            try:
                spec.check(parameter.value)
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def applied(parameters):
        changes = {p.name: by_name[p.name].check(p.value) for p in parameters if p.name in by_name}
        if changes and apply is not None:
            apply(changes)

    node.add_on_set_parameters_callback(validate)
    node.add_post_set_parameters_callback(applied)
    return validate


# --- process life ---------------------------------------------------------------------------

SPIN_TIMEOUT_SEC = 0.1   # how often the spin loop looks at the stop flag


class StopFlag:
    """Set by SIGINT/SIGTERM (see :func:`install_stop_signals`)."""

    def __init__(self):
        self.event = threading.Event()
        self.signal = None

    def __bool__(self):
        return self.event.is_set()

    def set(self, signum=None, _frame=None):
        self.signal = signum
        self.event.set()


def install_stop_signals(flag: StopFlag):
    """SIGINT and SIGTERM set ``flag`` instead of raising KeyboardInterrupt / killing."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, flag.set)


def make_executor(context=None, kind=None):
    """An ``EventsExecutor`` (about 3x faster than SingleThreadedExecutor across processes
    with these wheels), or SingleThreadedExecutor when it is not available or when
    ``kind`` / env ``QUANSER_IM_EXECUTOR`` says ``single``. Drive it with ``spin_once``
    (``EventsExecutor.spin()`` busy-loops without running callbacks in rclpy 7.1.6)."""
    import rclpy.executors
    kind = kind or os.environ.get("QUANSER_IM_EXECUTOR", "events")
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except (ImportError, AttributeError):  # pragma: no cover - older rclpy
            pass
    return rclpy.executors.SingleThreadedExecutor(context=context)


def spin_until_stopped(executor, stop: StopFlag, context=None, timeout_sec=SPIN_TIMEOUT_SEC):
    """``spin_once`` until SIGINT/SIGTERM set ``stop`` or the context is shut down."""
    from rclpy.executors import ExternalShutdownException
    spin_once = executor.spin_once
    ok = context.ok if context is not None else (lambda: True)
    try:
        while not stop and ok():
            spin_once(timeout_sec=timeout_sec)
    except ExternalShutdownException:
        pass


def _init_rclpy(args):
    """rclpy.init without rclpy's signal handlers; bad ``--ros-args`` -> StartupError.
    rcl prints its own '[ERROR] ... Failed to parse' line first: keep fd 2 aside during
    init so that the one line from :func:`run_node` is all a user sees."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
            error = None
        except Exception as exc:  # RCLError, a pybind11 type
            error = exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        if error is None:
            captured.seek(0)
            text = captured.read()
            if text:  # warnings printed during a successful init: pass them on
                os.write(2, text)
            return
    detail = str(error).replace("failed to initialize rcl: ", "").split(", at /")[0]
    detail = detail.split(". Error:")[0].strip()
    raise StartupError(f"invalid ROS arguments: {detail}")


def fail(program, message, code=2):
    """One line on stderr (no traceback); returns ``code`` for ``sys.exit``."""
    print(f"{program}: error: {message}", file=sys.stderr, flush=True)
    return code


def parameter_help(specs: Iterable[ParamSpec]):
    """Lines describing parameters for a ``--help`` text."""
    lines = []
    for spec in specs:
        default = str(spec.default).lower() if isinstance(spec.default, bool) else spec.default
        flags = ", read-only" if spec.read_only else ""
        lines.append(f"  {spec.name:14} {spec.valid_values()} (default {default}{flags})")
        if spec.description:
            lines.append(f"  {'':14} {spec.description}")
    return "\n".join(lines)


def run_node(factory: Callable[[], Any], program: str, args=None,
             executor_kind=None, usage=None) -> int:
    """Run a node process: returns its exit code (0 after SIGINT/SIGTERM, 2 on a
    :class:`StartupError` such as an invalid parameter, with one line on stderr).

    ``factory()`` builds the node after rclpy is initialised (it may raise StartupError);
    non-ROS command-line arguments are refused, except ``-h``/``--help`` when ``usage``
    is given (printed, exit 0). The node is destroyed and rclpy shut down
    on the way out, so DDS entities and shared-memory segments are released."""
    import rclpy
    from rclpy.utilities import remove_ros_args
    args = list(sys.argv if args is None else args)
    stop = StopFlag()
    install_stop_signals(stop)
    node = executor = None
    try:
        _init_rclpy(args)
        extra = remove_ros_args(args)[1:]
        if usage and extra and extra[0] in ("-h", "--help"):
            print(usage)
            return 0
        if extra:
            raise StartupError(f"unexpected argument(s) {' '.join(extra)!r}; "
                               "parameters go after --ros-args, e.g. --ros-args -p seed:=3")
        node = factory()
        executor = make_executor(kind=executor_kind)
        executor.add_node(node)
        spin_until_stopped(executor, stop, context=node.context)
        return 0
    except StartupError as error:
        return fail(program, str(error))
    finally:
        if executor is not None:
            try:
                executor.shutdown(timeout_sec=1.0)
            except Exception:  # pragma: no cover - best effort on the way out
                pass
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


# --- messages -------------------------------------------------------------------------------

_F64_LE = struct.Struct("<d")
_F64_BE = struct.Struct(">d")
_CDR_LE = b"\x00\x01"          # encapsulation: plain CDR, little endian
_FLOAT64_HEADER = _CDR_LE + b"\x00\x00"


def unpack_float64(data):
    """std_msgs/Float64 ``data`` from its serialized CDR bytes (raw subscription)."""
    if data[1] & 1:
        return _F64_LE.unpack_from(data, 4)[0]
    return _F64_BE.unpack_from(data, 4)[0]


def pack_float64(value):
    """Serialized CDR bytes of std_msgs/Float64(data=value), for ``publisher.publish``."""
    return _FLOAT64_HEADER + _F64_LE.pack(value)


def make_joint_state(k, state, voltage, msg=None):
    """A sensor_msgs/JointState of a cart-pole (DESIGN §3): stamp k·dt, names (cart,
    pole), position (x, θ), velocity (ẋ, θ̇), effort (V applied, 0)."""
    from sensor_msgs.msg import JointState
    msg = JointState() if msg is None else msg
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_from_tick(k)
    msg.name = list(JOINT_NAMES)
    x, theta, x_dot, theta_dot = state
    msg.position = [float(x), float(theta)]
    msg.velocity = [float(x_dot), float(theta_dot)]
    msg.effort = [float(voltage), 0.0]
    return msg


def joint_state_values(msg):
    """(k, (x, θ, ẋ, θ̇), V) of a cart-pole JointState; ValueError if it is not one."""
    if tuple(msg.name) != JOINT_NAMES or len(msg.position) != 2 or len(msg.velocity) != 2:
        raise ValueError(f"not a cart-pole joint state: names {list(msg.name)}")
    k = tick_from_stamp(msg.header.stamp.sec, msg.header.stamp.nanosec)
    voltage = msg.effort[0] if len(msg.effort) else 0.0
    return k, (msg.position[0], msg.position[1], msg.velocity[0], msg.velocity[1]), voltage


class JointStateCdr:
    """Serialized cart-pole JointStates without building Python messages (the hot path).

    The layout (empty frame_id, names cart/pole, three 2-element arrays) follows the CDR
    alignment rules and is checked once against ``rclpy.serialization`` of a template, so
    :meth:`pack` gives exactly the bytes rclpy would (padding zeroed). :meth:`unpack`
    reads that layout back and falls back to full deserialisation for any other
    JointState (another frame_id, other joints, big-endian...)."""

    def __init__(self, names=JOINT_NAMES):
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import JointState
        self._msg_type = JointState
        out = bytearray(_CDR_LE + b"\x00\x00")
        constant = [(0, 4)]                      # (start, end) of bytes that never change

        def align(n):
            out.extend(bytes((-(len(out) - 4)) % n))   # CDR aligns relative to byte 4

        def const(chunk):
            constant.append((len(out), len(out) + len(chunk)))
            out.extend(chunk)

        def string(text):
            align(4)
            raw = text.encode() + b"\x00"
            const(struct.pack("<I", len(raw)) + raw)

        self.stamp_offset = len(out)
        out.extend(bytes(8))                     # int32 sec, uint32 nanosec
        string("")                               # frame_id
        align(4)
        const(struct.pack("<I", len(names)))
        for name in names:
            string(name)
        offsets = []
        for _ in range(3):                       # position, velocity, effort
            align(4)
            const(struct.pack("<I", 2))
            align(8)
            offsets.append(len(out))
            out.extend(bytes(16))
        self.position_offset, self.velocity_offset, self.effort_offset = offsets
        self.size = len(out)
        self._constant = tuple((s, e, bytes(out[s:e])) for s, e in constant)
        self._layout = struct.Struct(
            f"<{self.stamp_offset}xiI{self.position_offset - self.stamp_offset - 8}xdd"
            f"{self.velocity_offset - self.position_offset - 16}xdd"
            f"{self.effort_offset - self.velocity_offset - 16}xd8x")
        # pack: one Struct call, the constant bytes between the values passed as strings
        template = bytes(out)
        so, po, vo, eo = (self.stamp_offset, self.position_offset, self.velocity_offset,
                          self.effort_offset)
        self._chunks = (template[:so], template[so + 8:po], template[po + 16:vo],
                        template[vo + 16:eo], template[eo + 8:])
        self._whole = struct.Struct("<{}siI{}sdd{}sdd{}sd{}s".format(
            *(len(chunk) for chunk in self._chunks)))
        # Check the layout against rclpy's own serialisation of the same message.
        values_in = self._layout.unpack
        values = (0.25, -1.5, 3.0e-7, 1.0e300, -4.75)
        msg = make_joint_state(123457, values[:4], values[4], JointState())
        msg.name = list(names)
        expected = serialize_message(msg)
        if len(expected) != self.size or not self._matches(expected) \
                or self._layout.unpack(expected) != (246, 914_000_000) + values \
                or not self._matches(self.pack(123457, *values)) \
                or self._layout.unpack(self.pack(123457, *values)) != values_in(expected):
            raise RuntimeError("JointStateCdr: unexpected JointState CDR layout")

    def _matches(self, data):
        return len(data) == self.size and all(data[s:e] == chunk for s, e, chunk in self._constant)

    def pack(self, k, x, theta, x_dot, theta_dot, voltage):
        """Serialized JointState of tick k with state (x, θ, ẋ, θ̇) and voltage V."""
        head, mid1, mid2, mid3, tail = self._chunks
        sec, rest = divmod(k, TICKS_PER_SECOND)
        return self._whole.pack(head, sec, rest * NANOSECONDS_PER_TICK, mid1, x, theta, mid2,
                                x_dot, theta_dot, mid3, voltage, tail)

    def unpack(self, data):
        """(k, (x, θ, ẋ, θ̇), V) from serialized JointState bytes."""
        if self._matches(data):
            sec, nanosec, x, theta, x_dot, theta_dot, voltage = self._layout.unpack(data)
            return tick_from_stamp(sec, nanosec), (x, theta, x_dot, theta_dot), voltage
        from rclpy.serialization import deserialize_message
        return joint_state_values(deserialize_message(data, self._msg_type))
