"""The agent's side of the plant contract (DESIGN §3): N sims or bridges reached over ROS,
driven together in lockstep behind :class:`cartpole_sim.plant.VecPlant`, the interface
:class:`tasks.VecTaskEnv` drives. The task logic (action repeat,
rewards, end rules) stays in the task env: the same code scores local and remote plants.

A plant that stops answering raises :class:`PlantTimeoutError` after ``timeout`` seconds.
"""
import time
from collections import deque

import numpy as np
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from cartpole_sim import contract, tasks
from cartpole_sim.ros_common.names import normalise_namespace, topic_name
from cartpole_sim.ros_common.params import ParameterError
from cartpole_sim.ros_common.process import JobError
from cartpole_sim.ros_common.waiting import spin_until

TRANSPORTS = ("ros", "local")      # plants over ROS, or the same number in-process
PLANTS_DEFAULT = ["/cartpole"]
PARAMETER_RESEND_SEC = 2.0          # a parameter request unanswered this long is sent again
SHARING_CHECK_PERIOD = 20           # commands between checks that each plant is alone
# A killed process's endpoints stay in the ROS graph until its DDS participant lease ends
# (Fast DDS: 20 s), e.g. a resumed run's own killed predecessor: at connect, a sharing
# problem must outlive this before it is taken for a live second commander.
SHARING_SETTLE_SEC = 30.0


class PlantTimeoutError(JobError):
    """A plant did not answer within the timeout."""


class RemotePlants:
    """Plants in ``namespaces`` (e.g. ``["/cartpole_0", "/cartpole_1"]``), driven in lockstep.

    Commands to all plants go out together and their states are gathered together, so
    inference can be batched across plants (thesis §6.1, as processes).
    """

    def __init__(self, node, executor, namespaces, timeout=10.0):
        self.node, self.executor = node, executor
        self.namespaces = [normalise_namespace(ns) for ns in namespaces]
        self.num_envs = len(self.namespaces)
        self.timeout = float(timeout)
        self.hold_steps = None
        self.state = np.zeros((self.num_envs, 4))
        self._inbox = [deque() for _ in self.namespaces]     # raw CDR as received
        self._pending = [[] for _ in self.namespaces]        # decoded new states
        self._last_tick = [-1] * self.num_envs
        self._codec = contract.JointStateCdr()
        self._publishers = [node.create_publisher(
            Float64, topic_name(ns, contract.CMD_VOLTAGE_TOPIC),
            contract.COMMAND_QOS) for ns in self.namespaces]
        self._subscriptions = [node.create_subscription(
            JointState, topic_name(ns, contract.JOINT_STATES_TOPIC),
            lambda data, inbox=inbox: inbox.append(data), contract.STATE_QOS,
            raw=True)                                          # raw CDR bytes, decoded lazily
            for ns, inbox in zip(self.namespaces, self._inbox)]
        self._reset_clients = [node.create_client(
            Trigger, topic_name(ns, contract.RESET_SERVICE))
            for ns in self.namespaces]
        self._parameter_clients = None
        self._commands = 0

    # -- connection -----------------------------------------------------------------------
    def _spin_until(self, done, what):
        """Spin until ``done()``; PlantTimeoutError naming ``what`` (a string, or a
        callable giving one at that moment) after ``timeout`` seconds."""
        def timed_out():
            return PlantTimeoutError(
                f"{what() if callable(what) else what}: no answer within {self.timeout:g} s "
                "(is the sim or bridge running, in this ROS_DOMAIN_ID?)")
        spin_until(self.executor, done, self.timeout, timed_out)

    def _silent(self, indices, expected):
        """'plant /a, /b' of the plants in ``indices`` whose inbox holds < ``expected``."""
        names = [self.namespaces[i] for i in indices if len(self._pending[i]) < expected]
        return f"plant{'s' if len(names) > 1 else ''} {', '.join(names)}"

    def connect(self):
        """Wait until every plant's topics, reset and parameter services are matched."""
        for ns, client, publisher, subscription in zip(
                self.namespaces, self._reset_clients, self._publishers, self._subscriptions):
            self._spin_until(lambda: client.service_is_ready()
                             and publisher.get_subscription_count() > 0
                             and subscription.get_publisher_count() > 0,
                             f"plant {ns}")
        self._parameter_clients = [
            self.node.create_client(SetParameters, self._parameter_service(ns))
            for ns in self.namespaces]
        for ns, client in zip(self.namespaces, self._parameter_clients):
            self._spin_until(client.service_is_ready, f"plant {ns}: its parameter service")
        self._settle_sharing()
        return self

    def _settle_sharing(self):
        """Wait until every plant is alone (up to SHARING_SETTLE_SEC), else JobError."""
        found = []                      # the problems of the last look: (namespace, why)

        def alone():
            first_look = not found
            found[:] = [(ns, why) for ns in self.namespaces
                        for why in [contract.sharing_problem(self.node, ns)] if why]
            if found and first_look:
                self.node.get_logger().warning(
                    f"plant {found[0][0]}: {found[0][1]}; waiting up to "
                    f"{SHARING_SETTLE_SEC:g} s for it to go (a process killed moments ago "
                    "stays in the ROS graph until its DDS lease ends)")
            return not found

        spin_until(self.executor, alone, SHARING_SETTLE_SEC, lambda: JobError(
            f"plant {found[0][0]}: {found[0][1]} (for {SHARING_SETTLE_SEC:g} s)"))

    def _check_alone(self, indices):
        """JobError unless each plant is one plant with this node as its one commander
        (DESIGN §3 isolation)."""
        for i in indices:
            problem = contract.sharing_problem(self.node, self.namespaces[i])
            if problem is not None:
                raise JobError(f"plant {self.namespaces[i]}: {problem}")

    def _parameter_service(self, namespace):
        """``<namespace>/<node>/set_parameters`` of the plant node (sim or bridge) living
        in ``namespace``, once the ROS graph lists it."""
        found = []

        def lookup():
            for service, _ in self.node.get_service_names_and_types():
                head, _, tail = service.rpartition("/")
                if tail == "set_parameters" and head.rpartition("/")[0] == namespace:
                    found.append(service)
                    return True
            return False

        self._spin_until(lookup, f"plant {namespace}: a node with parameters in {namespace}")
        return found[0]

    def configure(self, initial_state, hold_steps, seed=None):
        """Set every plant's ``initial_state`` (the task's start) and ``hold_steps`` (the
        action repeat), so one command returns one action's ticks; with ``seed``, plant i
        is reseeded ``seed + i``: the episodes of in-process env i of the same seed."""
        requests = {}
        for i in range(self.num_envs):
            parameters = [Parameter("initial_state", value=initial_state),
                          Parameter("hold_steps", value=int(hold_steps))]
            if seed is not None:
                parameters.append(Parameter("seed", value=int(seed) + i))
            requests[i] = SetParameters.Request(
                parameters=[p.to_parameter_msg() for p in parameters])
        # A service's first response can be lost to discovery (the server may not know
        # the client's response reader yet, though the client sees the server): the same
        # request is sent again every PARAMETER_RESEND_SEC until one answer comes. Setting
        # the same values twice before any reset changes nothing, the reseed included.
        calls = {i: [self._parameter_clients[i].call_async(r)] for i, r in requests.items()}
        resend_at = [time.monotonic() + PARAMETER_RESEND_SEC]

        def answered(i):
            return next((f for f in calls[i] if f.done()), None)

        def all_answered():
            if time.monotonic() >= resend_at[0]:
                resend_at[0] += PARAMETER_RESEND_SEC
                for i in calls:
                    if answered(i) is None:
                        calls[i].append(self._parameter_clients[i].call_async(requests[i]))
            return all(answered(i) is not None for i in calls)

        self._spin_until(all_answered, lambda: "plants " + ", ".join(
            self.namespaces[i] for i in calls if answered(i) is None) + " (setting parameters)")
        for i in calls:
            for result in answered(i).result().results:
                if not result.successful:
                    raise JobError(f"plant {self.namespaces[i]} refused its parameters: "
                                   f"{result.reason}")
        self.hold_steps = int(hold_steps)

    # -- cartpole_sim.plant.VecPlant --------------------------------------------------------
    def reset(self, indices, start=None):
        """Reset plants ``indices``; returns their initial states (len, 4). ``start`` is
        the plants' own ``initial_state`` (set by :meth:`configure`). States older than
        the episode's first tick (a plant's transient-local history) are skipped."""
        self._check_alone(indices)
        futures = {i: self._reset_clients[i].call_async(Trigger.Request()) for i in indices}
        self._spin_until(lambda: all(f.done() for f in futures.values()),
                         lambda: "plants " + ", ".join(self.namespaces[i] for i, f in
                                                       futures.items() if not f.done())
                         + " (reset)")
        for i, future in futures.items():
            response = future.result()
            if not response.success:
                raise JobError(f"plant {self.namespaces[i]} failed to reset: {response.message}")
            self._last_tick[i] = contract.reset_tick(response.message) - 1
        self._spin_until(lambda: all(self._collect(i, 1) for i in indices),
                         lambda: f"{self._silent(indices, 1)} (initial state after reset)")
        for i in indices:
            self.state[i] = self._pending[i].pop(0)
            if not np.isfinite(self.state[i]).all():
                raise JobError(f"plant {self.namespaces[i]} sent a non-finite initial state "
                               f"{self.state[i]}")
        return self.state[list(indices)]

    def _collect(self, i, count):
        """Move plant i's new states (ticks after the last one taken) from the inbox into
        its pending list; True once ``count`` are pending."""
        inbox, pending = self._inbox[i], self._pending[i]
        while inbox and len(pending) < count:
            tick, state, _ = self._codec.unpack(inbox.popleft())
            if tick > self._last_tick[i]:
                self._last_tick[i] = tick
                pending.append(state)
        return len(pending) >= count

    def advance(self, voltage, ticks, active=None):
        """Send one command to every (``active``) plant; returns the (ticks + 1, N, 4)
        trajectory. Idle plants are not commanded: their rows repeat their last state."""
        if ticks != self.hold_steps:
            raise ValueError(f"plants hold each command for {self.hold_steps} ticks, "
                             f"asked for {ticks}: call configure() first")
        commanded = np.flatnonzero(np.ones(self.num_envs, bool) if active is None else active)
        voltage = np.broadcast_to(voltage, self.num_envs)
        self._commands += 1
        if self._commands % SHARING_CHECK_PERIOD == 0:
            self._check_alone(commanded)
        for i in commanded:
            self._publishers[i].publish(contract.pack_float64(float(voltage[i])))
        self._spin_until(lambda: all(self._collect(i, ticks) for i in commanded),
                         lambda: f"{self._silent(commanded, ticks)} (states after a command)")
        trajectory = np.repeat(self.state[None], ticks + 1, axis=0)
        for i in commanded:
            trajectory[1:, i] = self._pending[i][:ticks]
            del self._pending[i][:ticks]
        if not np.isfinite(trajectory).all():
            i = int(np.flatnonzero(~np.isfinite(trajectory).all(axis=(0, 2)))[0])
            raise JobError(f"plant {self.namespaces[i]} sent a non-finite state "
                           f"{trajectory[:, i][~np.isfinite(trajectory[:, i]).all(axis=1)][0]}")
        self.state = trajectory[-1].copy()
        return trajectory

    def random_state(self):
        """None: the plants' generators live in their processes (reseeded by configure)."""
        return None

    def set_random_state(self, states):
        """Nothing to restore here: a resumed run reseeds remote plants instead."""

    def destroy(self):
        for entity in self._publishers:
            self.node.destroy_publisher(entity)
        for entity in self._subscriptions:
            self.node.destroy_subscription(entity)
        for entity in self._reset_clients + list(self._parameter_clients or []):
            self.node.destroy_client(entity)


def parse_plants(value):
    """Plant namespaces from a ROS string array or one comma-separated string."""
    names = value.split(",") if isinstance(value, str) else list(value)
    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise ParameterError("parameter 'plants' needs at least one namespace, "
                             "e.g. -p plants:=\"[/cartpole_0, /cartpole_1]\"")
    try:
        return [normalise_namespace(n) for n in names]
    except ValueError as error:
        raise ParameterError(f"invalid value for parameter 'plants': {error}") \
            from None


def declare_plants(node):
    """The ``plants`` parameter of an agent node: a string array or a comma-separated
    string of namespaces (default ``[/cartpole]``)."""
    from rcl_interfaces.msg import ParameterDescriptor
    value = node.declare_parameter("plants", PLANTS_DEFAULT,
                                   ParameterDescriptor(dynamic_typing=True)).value
    return parse_plants(value)


def check_transport(task_id, transport):
    """ParameterError when ``task_id`` cannot run over ``transport`` (the pendulum has no
    plant node)."""
    if transport == "ros" and tasks.get_task(task_id).plant != "cartpole":
        raise ParameterError(f"task {task_id} has no plant over ROS; use -p transport:=local")


def make_task_env(task_id, plants, transport, seed, node=None, executor=None,
                  model="quanser_v19", timeout=10.0):
    """The task env over ``plants`` (namespaces): in-process when ``transport`` is
    ``local`` (one env per plant name, same episodes for the same seed), else the plants
    over ROS, connected and configured for the task (start, action repeat, seeds)."""
    check_transport(task_id, transport)
    spec = tasks.get_task(task_id)
    if transport == "local":
        return tasks.VecTaskEnv(task_id, len(plants), seed=seed, model=model)
    remote = RemotePlants(node, executor, plants, timeout).connect()
    remote.configure(spec.start, spec.action_repeat, seed)
    return tasks.VecTaskEnv(task_id, len(plants), plant=remote)
