"""Bridge latency (issue 12): device sample → published state, and command published →
sent to the device, p50/p99 at 500 Hz, idle and with both cores loaded.

The device is the fake device's own server and model (``hw_bridge.fake_device``) in a
child process of this script (``--serve``) that also notes, on this machine's monotonic
clock (one clock for every process), when each sample went out and when each command
came in. In this process an rclpy node resets the bridge (it calibrates), then publishes
a distinct voltage every 10 ms (a slow sine within ±1 V) for ``--seconds`` and takes
every state. A state is matched to its sample by its velocities (passed on unchanged,
unique while the cart moves), a command by its exact value. The command path includes
the wait for the bridge's next sample: it sends one command per sample (≤ 2 ms).

    .venv/bin/python benchmarks/bridge_latency.py [--seconds 10] [--load 0 2]
"""
import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

import numpy as np  # noqa: E402

NAMESPACE = "/bench_bridge"
COMMAND_PERIOD = 0.01
RESET_TIMEOUT = 120.0


def serve(log_path):
    """The fake device (physics) on a free port, noting send and receive times."""
    import gc
    import signal
    gc.freeze()       # what this process imported (torch) is never scanned: no 50 ms pauses

    from hw_bridge import fake_device
    from hw_bridge.device_model import DeviceModel, PhysicsSource

    class TimedServer(fake_device.FakeDeviceServer):
        def _run_slot(self, due):
            super()._run_slot(due)
            if self.client is not None:
                sent.append((time.monotonic(), *self.model.sample[2:]))

    class CommandTimes:
        """A command log that notes the monotonic time of each line (TIME VOLTS)."""

        def write(self, line):
            received.append((time.monotonic(), float(line.split()[1])))

    sent, received = [], []
    model_rng, fault_rng = fake_device.generators(0)
    listener = fake_device.listen("127.0.0.1", 0)
    server = TimedServer(DeviceModel(PhysicsSource(model_rng)), listener, 500.0,
                         rng=fault_rng, command_log=CommandTimes())
    signal.signal(signal.SIGINT, server.stop)
    signal.signal(signal.SIGTERM, server.stop)
    print(f"bridge_latency device: listening on 127.0.0.1:{listener.getsockname()[1]}",
          flush=True)
    server.serve()
    Path(log_path).write_text(json.dumps({"sent": sent, "received": received}))
    return 0


def drive(node, executor, seconds):
    """Reset the bridge, then publish a command every 10 ms for ``seconds``; returns
    (states [(t, ẋ, θ̇)], commands [(t, volts)])."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger

    from cartpole_sim import contract
    states, commands = [], []
    node.create_subscription(JointState, f"{NAMESPACE}/joint_states", lambda m: states.append(
        (time.monotonic(), m.velocity[0], m.velocity[1])), contract.STATE_QOS)
    publisher = node.create_publisher(Float64, f"{NAMESPACE}/cmd_voltage", contract.COMMAND_QOS)
    reset = node.create_client(Trigger, f"{NAMESPACE}/reset")
    deadline = time.monotonic() + RESET_TIMEOUT
    while not (reset.service_is_ready() and publisher.get_subscription_count()):
        if time.monotonic() > deadline:
            raise RuntimeError("the bridge's reset service did not appear")
        executor.spin_once(timeout_sec=0.05)
    future = reset.call_async(Trigger.Request())
    while not future.done():
        if time.monotonic() > deadline:
            raise RuntimeError("the bridge did not answer its reset")
        executor.spin_once(timeout_sec=0.05)
    if not future.result().success:
        raise RuntimeError(f"reset failed: {future.result().message}")
    del states[:]
    start = next_command = time.monotonic()
    i = 0
    while time.monotonic() - start < seconds:
        now = time.monotonic()
        if now >= next_command:
            volts = math.sin(2 * math.pi * 0.5 * (now - start)) + i * 1e-9     # distinct
            commands.append((time.monotonic(), volts))
            publisher.publish(Float64(data=volts))
            i += 1
            next_command += COMMAND_PERIOD
        executor.spin_once(timeout_sec=0.001)
    return states, commands


def latencies_ms(device, states, commands):
    """(sample → state, command → device) latencies in ms, matched as the docstring says."""
    sent = {}
    for t, x_dot, theta_dot in device["sent"]:
        sent.setdefault((x_dot, theta_dot), []).append(t)
    unique = {key: times[0] for key, times in sent.items() if len(times) == 1}
    to_state = [(t - unique[(x_dot, theta_dot)]) * 1e3 for t, x_dot, theta_dot in states
                if (x_dot, theta_dot) in unique]
    first_seen = {}
    for t, volts in device["received"]:
        first_seen.setdefault(volts, t)
    to_device = [(first_seen[volts] - t) * 1e3 for t, volts in commands if volts in first_seen]
    return to_state, to_device


def summary(values):
    return {"count": len(values), "p50_ms": round(float(np.percentile(values, 50)), 3),
            "p99_ms": round(float(np.percentile(values, 99)), 3)}


def measure(load, seconds, folder):
    """One condition: a fresh device and bridge, ``load`` busy loops beside them."""
    from realtime_deadlines import cpu_load
    log = Path(folder) / f"device_{load}.json"
    device_argv = [sys.executable, os.path.abspath(__file__), "--serve", str(log)]
    domain, lock = common.acquire_ros_domain()
    with lock, common.bridge_plant(domain, folder, NAMESPACE, device_argv), \
            common.ros_client(domain, "bridge_latency") as (node, executor), cpu_load(load):
        states, commands = drive(node, executor, seconds)
    device = json.loads(log.read_text())
    to_state, to_device = latencies_ms(device, states, commands)
    return {"load_processes": load, "seconds": seconds, "states": len(states),
            "commands": len(commands), "sample_to_state": summary(to_state),
            "command_to_device": summary(to_device)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--load", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--serve", metavar="LOG", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        return serve(args.serve)
    with tempfile.TemporaryDirectory() as folder:
        results = [measure(load, args.seconds, folder) for load in args.load]
    common.print_table(
        ["load", "states", "sample→state p50 ms", "p99 ms", "commands", "command→device p50 ms",
         "p99 ms"],
        [[r["load_processes"], r["sample_to_state"]["count"], r["sample_to_state"]["p50_ms"],
          r["sample_to_state"]["p99_ms"], r["command_to_device"]["count"],
          r["command_to_device"]["p50_ms"], r["command_to_device"]["p99_ms"]] for r in results])
    common.write_results("bridge_latency", {
        "what": "latency through the bridge at 500 Hz: device sample sent → JointState "
                "received by a node of another process, and Float64 command published → "
                "received by the device (includes the wait for the bridge's next sample)",
        "command": common.command_line(__file__, argv), "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
