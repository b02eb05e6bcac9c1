"""The plant contract (DESIGN §3), the one place it is written: topic and service names,
their QoS, plant time (stamps from an integer tick count), and the messages of a
cart-pole plant, typed (:func:`make_joint_state`, :func:`joint_state_values`) and as raw
CDR bytes for the hot path (:class:`JointStateCdr`, :func:`pack_float64`,
:func:`unpack_float64`).

Sims, bridges, plant clients and recorders all import it. At import only ``rclpy.qos`` is
loaded (for the QoS constants); the message packages are imported where they are needed.
"""
import struct

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cartpole_sim.ros_common.names import topic_name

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


UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"     # rmw's name of a node not discovered yet


def node_names(endpoints):
    """'/ns/name, …' of the nodes behind endpoint infos (``get_publishers_info_by_topic``)."""
    return ", ".join(sorted(
        f"{e.node_namespace.rstrip('/')}/{e.node_name}"
        if e.node_name and e.node_name != UNKNOWN_NODE else "a node not known by name yet"
        for e in endpoints))


def sharing_problem(node, namespace):
    """Why the plant in ``namespace`` is not one plant with one commander, or None: DESIGN
    §3's isolation, from the ROS graph as ``node`` sees it (its own endpoints count, so a
    plant and its commander each see exactly one of everything)."""
    states = topic_name(namespace, JOINT_STATES_TOPIC)
    commands = topic_name(namespace, CMD_VOLTAGE_TOPIC)
    reset = topic_name(namespace, RESET_SERVICE)
    plants = node.get_publishers_info_by_topic(states)
    if len(plants) > 1:
        return (f"{len(plants)} plants publish {states} ({node_names(plants)}); a namespace "
                "holds one plant")
    commanders = node.get_publishers_info_by_topic(commands)
    if len(commanders) > 1:
        return (f"{len(commanders)} commanders publish {commands} ({node_names(commanders)});"
                " a plant has exactly one")
    clients = node.count_clients(reset)
    if clients > 1:
        return f"{clients} clients drive {reset}; a plant has exactly one commander"
    return None


class SharingWatch:
    """A plant's side of DESIGN §3's isolation: :meth:`check` gives the problem
    :func:`sharing_problem` finds now, or None, and logs it when it appears or changes,
    and when it is gone. While there is one, the plant refuses resets (no episode starts
    on a shared plant); the agent stops the run."""

    def __init__(self, node, namespace):
        self.node, self.namespace = node, namespace
        self.problem = None                 # the last one logged
        self.refused_resets = 0             # resets refused since the plant started

    def check(self):
        problem = sharing_problem(self.node, self.namespace)
        if problem != self.problem:
            if problem is None:
                self.node.get_logger().info("one plant, one commander again")
            else:
                self.node.get_logger().error(f"{problem} (a process killed moments ago stays "
                                             "in the ROS graph until its DDS lease ends)")
            self.problem = problem
        return problem

    def refusal(self):
        """The answer to a reset while the plant is shared (``refused: <problem>``, counted
        in :attr:`refused_resets`), or None: the reset may go ahead."""
        problem = self.check()
        if problem is None:
            return None
        self.refused_resets += 1
        return f"{REFUSED} {problem}"

    def stamp(self, message):
        """A successful reset's answer with the plant's count of refused resets added
        (``… refused_resets=<m>``): the agent compares it with the refusals it got itself,
        so a foreign client's refused resets are reported by the agent too."""
        return f"{message} {REFUSED_RESETS_FIELD}={self.refused_resets}"


REFUSED = "refused:"     # how a plant's failed reset response starts when it is shared
REFUSED_RESETS_FIELD = "refused_resets"   # a successful answer's count of refused resets
# A realtime plant's reset may take long (the bridge calibrates, centres and waits for the
# start: its longest reset fits in this); the agent waits this long for the answer.
REALTIME_RESET_SEC = 120.0


def _reset_field(response_message, name):
    """The integer field ``name=<v>`` of a plant's successful reset answer, or None."""
    for field in response_message.split():
        if field.startswith(name + "="):
            return int(field[len(name) + 1:])
    return None


def reset_tick(response_message):
    """The tick k of the first state of the episode a reset started, from the Trigger
    response message ``episode=<n> tick=<k> refused_resets=<m>`` of a plant."""
    tick = _reset_field(response_message, "tick")
    if tick is None:
        raise ValueError(f"no tick in reset response {response_message!r}")
    return tick


def reset_refusals(response_message):
    """The plant's count of refused resets m of its successful reset answer, or None for
    a plant that does not give it."""
    return _reset_field(response_message, REFUSED_RESETS_FIELD)


# --- topic names --------------------------------------------------------------------------

JOINT_NAMES = ("cart", "pole")
JOINT_STATES_TOPIC = "joint_states"
CMD_VOLTAGE_TOPIC = "cmd_voltage"
RESET_SERVICE = "reset"
CMD_VOLTAGE_TYPE = "std_msgs/msg/Float64"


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
