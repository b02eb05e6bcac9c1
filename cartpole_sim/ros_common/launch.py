"""Start several processes, supervise them, stop them all cleanly (no ROS import).

Children run in their own session, so a terminal's Ctrl-C reaches only the supervisor,
which then stops every child in order: SIGINT, then SIGTERM, then SIGKILL, each after a
grace period; a supervisor killed outright takes its children with it (SIGTERM).
Launchers (``system``, ``rehearse``) read their own ``--ros-args -p name:=value`` with
:func:`parse_launch_parameters` and say what is wrong with :class:`UsageError`.
"""
import ctypes
import os
import re
import signal
import subprocess
import sys
import time

STOP_SIGNALS = ((signal.SIGINT, 5.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0))
PR_SET_PDEATHSIG = 1
BOOLEANS = ("true", "false")


class UsageError(ValueError):
    """A launcher's argument is wrong (one line, exit 2)."""


def parse_launch_parameters(argv):
    """{name: value} from ``--ros-args -p name:=value …``; anything else is a UsageError."""
    if not argv:
        return {}
    if argv[0] != "--ros-args":
        raise UsageError(f"unexpected argument {argv[0]!r}")
    values, rest = {}, argv[1:]
    while rest:
        if rest[0] in ("-p", "--param") and len(rest) > 1 and ":=" in rest[1]:
            name, value = rest[1].split(":=", 1)
            values[name] = value
            rest = rest[2:]
        else:
            raise UsageError(f"only '-p name:=value' parameters are understood, got {rest[0]!r}")
    return values


def boolean_parameter(values, name):
    """The launcher parameter ``name`` of ``values`` as a bool (UsageError otherwise)."""
    if values[name] not in BOOLEANS:
        raise UsageError(f"invalid value {values[name]!r} for parameter '{name}'; "
                         f"valid values: {', '.join(BOOLEANS)}")
    return values[name] == "true"


def ros2_command(package, executable, *args):
    """argv of ``ros2 run package executable args…`` with this environment's ``ros2``."""
    ros2 = os.path.join(os.path.dirname(sys.executable), "ros2")
    return [ros2 if os.path.exists(ros2) else "ros2", "run", package, executable, *args]


def _die_with_parent():
    """In the child: get SIGTERM when the parent dies, even by SIGKILL (Linux prctl)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def start_child(argv, **popen_args):
    """Popen ``argv`` in its own session (a terminal's Ctrl-C reaches only the parent, which
    stops its children in order) that is ended with SIGTERM if the parent dies."""
    return subprocess.Popen(argv, start_new_session=True, preexec_fn=_die_with_parent,
                            **popen_args)


class ProcessGroup:
    """Named child processes that live and die together."""

    def __init__(self, env=None):
        self.env = dict(os.environ if env is None else env)
        self.processes = {}

    def start(self, name, argv, **popen_args):
        self.processes[name] = start_child(argv, env=self.env, **popen_args)
        return self.processes[name]

    def start_and_wait(self, name, argv, log, pattern, timeout):
        """Start ``argv`` as ``name``, its output (stdout and stderr) into the file ``log``,
        and wait until that output matches ``pattern``: the match; RuntimeError naming the
        log and ending with its last lines when the process ends first or ``timeout``
        seconds pass."""
        with open(log, "wb") as out:
            process = self.start(name, argv, stdout=out, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while True:
            with open(log, encoding="utf-8", errors="replace") as handle:
                output = handle.read()
            match = re.search(pattern, output)
            if match:
                return match
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{name} did not start ({log}):\n{output[-2000:]}")
            time.sleep(0.05)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    def wait(self, main, poll=0.1):
        """Wait for ``main`` to finish and return its exit code; any other child exiting
        first is a failure (exit code 1). Ctrl-C or SIGTERM stops everything (130/143)."""
        received = []

        def on_signal(signum, _frame):
            received.append(signum)

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not received:
                code = self.processes[main].poll()
                if code is not None:
                    return code
                for name, process in self.processes.items():
                    if name != main and process.poll() is not None:
                        print(f"[launch] {name} exited with code {process.returncode}; "
                              "stopping the others", file=sys.stderr)
                        return 1
                time.sleep(poll)
            print("[launch] interrupted: stopping all processes", file=sys.stderr)
            return 128 + received[0]
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            self.stop()

    def stop(self):
        """Stop every child still running, escalating SIGINT → SIGTERM → SIGKILL."""
        for signum, grace in STOP_SIGNALS:
            running = [p for p in self.processes.values() if p.poll() is None]
            if not running:
                break
            for process in running:
                try:
                    os.killpg(process.pid, signum)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in running):
                time.sleep(0.05)
