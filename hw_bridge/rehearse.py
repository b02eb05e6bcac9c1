"""``ros2 run hw_bridge rehearse``: what a user runs before touching the real robot.

    ros2 run hw_bridge rehearse                                   # the classical controller
    ros2 run hw_bridge rehearse --ros-args -p checkpoint:=runs/trpo-CartpoleStabShort-v0-s0

Starts the physics-backed fake device (``fake_device``, on a free local port), the bridge
in front of it, a recorder (``-p record:=true``: every topic into ``<out>/rehearsal.mcap``)
and the driver: the classical swing-up controller, or ``ros2 run rl_agent run`` on a
trained policy (``-p checkpoint:=RUN``). It prints the driver's returns, then the bridge's
last diagnostics (the safety figures: watchdog trips, limit hits, faults, drops …).

Its own parameters: ``checkpoint`` ("": the controller), ``task`` (the controller's task,
``CartpoleSwingShort-v0``; with a checkpoint, the run's own), ``episodes`` (1),
``hold_upright`` (``auto``: for the stabilisation tasks the fake device's stand-in person
holds the pole upright until the first command), ``device_args`` (more fake-device flags,
e.g. ``"--jitter-ms 1"``), ``max_voltage`` (the bridge's, 5), ``record`` (true), ``out``
(``rehearsals/<time>``), ``isolate`` (true: a ROS domain of its own, as for ``system``).
"""
import json
import os
import shlex
import socket
import sys
import threading
import time

from cartpole_sim import physics, tasks
from cartpole_sim.controller_node import CARTPOLE_TASKS
from cartpole_sim.ros_common.domains import isolate as isolate_domain
from cartpole_sim.ros_common.launch import (ProcessGroup, UsageError, parse_launch_parameters,
                                            ros2_command)
from cartpole_sim.ros_common.params import (EPISODES_MAX, ParameterError, ParamSpec,
                                            check_texts, launcher_usage, refuse_unknown)
from cartpole_sim.ros_common.paths import output_problem
from cartpole_sim.ros_common.process import fail, security_refusal
from hw_bridge.safety import DEFAULT_MAX_VOLTAGE, VOLTAGE_CEILING

CONTROLLER_TASK = "CartpoleSwingShort-v0"
BAG_NAME = "rehearsal.mcap"
OWN_PARAMETERS = (
    ParamSpec("checkpoint", "", str, description="a run directory ('': the controller)"),
    ParamSpec("task", "", str, choices=("",) + CARTPOLE_TASKS,
              description=f"'': {CONTROLLER_TASK}, or the checkpoint's own"),
    ParamSpec("episodes", 1, int, minimum=1, maximum=EPISODES_MAX),
    ParamSpec("hold_upright", "auto", str, choices=("auto", "true", "false"),
              description="auto: for the stabilisation tasks"),
    ParamSpec("device_args", "", str, description="more fake-device flags"),
    ParamSpec("max_voltage", DEFAULT_MAX_VOLTAGE, float, minimum=0.0, exclusive_minimum=True,
              maximum=VOLTAGE_CEILING, description="the bridge's"),
    ParamSpec("record", True, bool, description=f"every topic into <out>/{BAG_NAME}"),
    ParamSpec("out", "", str, description="'': rehearsals/<time>"),
    ParamSpec("isolate", True, bool, description="a ROS domain of its own"),
)
NAMESPACE = "/cartpole"
DEVICE_READY_TIMEOUT = 30.0
USAGE = launcher_usage("ros2 run hw_bridge rehearse", OWN_PARAMETERS)


def free_port():
    """A TCP port nobody listens on now (for the fake device)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def checkpoint_task(checkpoint):
    """The task of a run directory (its run.json), or "" when it cannot be read."""
    directory = checkpoint if os.path.isdir(checkpoint) else os.path.dirname(checkpoint)
    try:
        with open(os.path.join(directory, "run.json"), encoding="utf-8") as handle:
            description = json.load(handle)
    except (OSError, ValueError, RecursionError):     # unreadable, not JSON, too deep
        return ""
    task = description.get("task", "") if isinstance(description, dict) else ""
    return task if isinstance(task, str) else ""


def plan(values, port):
    """(task, isolate, {name: argv}) of the rehearsal: the device, the bridge, the
    recorder and the driver (last)."""
    try:
        refuse_unknown(values, OWN_PARAMETERS)
        own = check_texts(OWN_PARAMETERS, values)
    except ParameterError as error:
        raise UsageError(str(error)) from None
    checkpoint = own["checkpoint"]
    if checkpoint and not os.path.exists(checkpoint):
        raise UsageError(f"no run directory or checkpoint at {checkpoint!r}")
    task = own["task"] or (checkpoint_task(checkpoint) if checkpoint else CONTROLLER_TASK)
    if task and task not in CARTPOLE_TASKS:
        raise UsageError(f"the run at {checkpoint!r} was trained on {task}, which has no "
                         "cart-pole plant to rehearse on")
    if own["hold_upright"] == "auto":
        hold = bool(task) and tasks.TASKS[task].start == "upright"
    else:
        hold = own["hold_upright"] == "true"
    try:
        device_flags = shlex.split(own["device_args"])
    except ValueError as error:
        raise UsageError(f"parameter 'device_args': {error}") from None
    processes = {"device": ros2_command(
        "hw_bridge", "fake_device", "--port", str(port), "--source", "physics",
        *(["--hold-upright"] if hold else []), *device_flags)}
    processes["bridge"] = ros2_command(
        "hw_bridge", "bridge", "--ros-args", "-r", f"__ns:={NAMESPACE}", "-p", "host:=127.0.0.1",
        "-p", f"port:={port}", "-p", f"max_voltage:={own['max_voltage']}")
    out = own["out"] or os.path.join("rehearsals", time.strftime("%Y%m%d-%H%M%S"))
    problem = output_problem(out)
    if problem:
        raise UsageError(f"invalid value {out!r} for parameter 'out': {problem}")
    if own["record"]:
        processes["record"] = ros2_command(
            "rl_agent", "record", "--ros-args", "-p", f"out:={os.path.join(out, BAG_NAME)}")
    episodes = ("-p", f"episodes:={own['episodes']}")
    if checkpoint:
        processes["driver"] = ros2_command(
            "rl_agent", "run", "--ros-args", "-p", f"checkpoint:={checkpoint}", *episodes,
            "-p", f"plants:=[{NAMESPACE}]",
            *(("-p", f"task:={own['task']}") if own["task"] else ()))
    else:
        processes["driver"] = ros2_command(
            "cartpole_sim", "controller", "--ros-args", "-p", f"task:={task}", *episodes,
            "-p", f"namespace:={NAMESPACE}",
            "-p", f"velocity_filter:={physics.VELOCITY_FILTER}")
    return task, own["isolate"], processes


class DiagnosticsWatch:
    """The bridge's last DiagnosticStatus from ``/diagnostics``, watched in a thread."""

    def __init__(self):
        self.last = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _spin(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from cartpole_sim.ros_common.process import make_executor
        context = rclpy.Context()
        context.init(args=[])
        node = rclpy.create_node("rehearse", context=context)
        executor = make_executor(context=context)
        executor.add_node(node)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        try:
            while not self._stop.is_set():
                executor.spin_once(timeout_sec=0.1)
        finally:
            node.destroy_node()
            context.try_shutdown()

    def _on_diagnostics(self, message):
        for status in message.status:
            if "bridge" in status.name:
                self.last = status

    def summary(self):
        """One line of the bridge's figures, or why there are none."""
        if self.last is None:
            return "no diagnostics from the bridge"
        figures = ", ".join(f"{item.key} {item.value}" for item in self.last.values)
        return f"{self.last.message}; {figures}"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(USAGE + "\n" + __doc__)
        return 0
    if security_refusal():      # its children would refuse; say it once, before any starts
        return fail("rehearse", security_refusal())
    port = free_port()
    try:
        task, isolate, processes = plan(parse_launch_parameters(argv), port)
    except UsageError as error:
        print(f"rehearse: error: {error} (see --help)", file=sys.stderr)
        return 2
    env = dict(os.environ)
    try:
        held = isolate_domain(env, "rehearse") if isolate else None
    except RuntimeError as error:
        print(f"rehearse: error: {error}; use -p isolate:=false", file=sys.stderr)
        return 1
    os.environ.update(env)            # this process watches the same domain
    print(f"rehearse: {task or 'the checkpoint'} through the bridge on a fake device "
          f"(127.0.0.1:{port})", flush=True)
    device_log = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"fake_device_{port}.log")
    with ProcessGroup(env) as group, DiagnosticsWatch() as diagnostics:
        try:
            group.start_and_wait("device", processes.pop("device"), device_log,
                                 r"listening on", DEVICE_READY_TIMEOUT)
        except RuntimeError as error:
            print(f"rehearse: error: {error}", file=sys.stderr)
            return 1
        for name, process_argv in processes.items():
            group.start(name, process_argv)
        code = group.wait("driver")
    print(f"rehearse: safety: {diagnostics.summary()}", flush=True)
    if "record" in processes:
        print(f"rehearse: recorded {processes['record'][-1].split(':=', 1)[1]}", flush=True)
    print(f"rehearse: finished with exit code {code}", flush=True)
    if held is not None:
        held.close()
    return code
