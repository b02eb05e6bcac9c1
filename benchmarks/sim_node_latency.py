"""Round-trip latency of the sim node in lockstep against the bare rclpy floor.

In one run, between this process (the client) and one server process each:

(a) floor: a bare rclpy echo node (std_msgs/Float64 in, the same bytes straight back out)
    with the plant topics' QoS (contract.COMMAND_QOS in, STATE_QOS out) and the same
    executor style (EventsExecutor driven by spin_once, process.run_node);
(b) sim: ``ros2 run cartpole_sim sim`` in lockstep with hold_steps=1, one command in,
    one JointState out.

The client is the same code for both: it publishes a pre-serialized Float64 and waits
for the reply on a raw subscription (so client-side deserialisation does not blur the
comparison). Many short rounds alternate floor and sim (ABBA order) so that load from
other work on the machine hits both alike. Prints a table and writes
benchmarks/results/sim_node_latency.json.

    .venv/bin/python benchmarks/sim_node_latency.py [--rounds 40] [--round-trips 500]
"""
import argparse
import json
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

from cartpole_sim.ros_common.environment import this_machine_only  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "sim_node_latency.json"
TARGET_RATIO = 0.80
ECHO_NAMESPACE = "/bench_echo"
SIM_NAMESPACE = "/bench_sim"
REPLY_TIMEOUT = 10.0


# --- the echo server (a): `sim_node_latency.py --echo` ------------------------------------

def echo_main():
    from rclpy.node import Node
    from std_msgs.msg import Float64

    from cartpole_sim import contract
    from cartpole_sim.ros_common import process

    class Echo(Node):
        def __init__(self):
            super().__init__("echo", namespace=ECHO_NAMESPACE)
            # the reply topic carries Float64 bytes; its QoS is the state topic's
            publisher = self.create_publisher(Float64, "pong", contract.STATE_QOS)
            self.create_subscription(Float64, "ping", publisher.publish,
                                     contract.COMMAND_QOS, raw=True)

    return process.run_node(Echo, program="echo", args=[sys.argv[0]])


# --- the client ---------------------------------------------------------------------------

def start(argv, env, log):
    return subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def stop(process):
    if process.poll() is None:
        for signum, wait in ((signal.SIGINT, 10), (signal.SIGTERM, 5), (signal.SIGKILL, 5)):
            try:
                os.killpg(process.pid, signum)
            except ProcessLookupError:
                break
            try:
                process.wait(timeout=wait)
                break
            except subprocess.TimeoutExpired:
                continue
    return process.returncode


class Target:
    """One server as the client sees it: a raw publisher and a raw reply counter."""

    def __init__(self, node, name, command_topic, reply_topic, reply_type, check):
        from std_msgs.msg import Float64

        from cartpole_sim import contract
        self.name = name
        self.replies = 0
        self.check = check
        self.last = None
        self.publisher = node.create_publisher(Float64, command_topic, contract.COMMAND_QOS)
        self.subscription = node.create_subscription(reply_type, reply_topic, self.on_reply,
                                                     contract.STATE_QOS, raw=True)
        self.latencies_ns = []
        self.seconds = 0.0

    def on_reply(self, data):
        self.replies += 1
        self.last = data


def percentile(sorted_values, q):
    index = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[index]


def run_round(executor, target, payloads, count, record=True):
    spin_once = executor.spin_once
    publish = target.publisher.publish
    clock = time.perf_counter_ns
    latencies = []
    begin = clock()
    for i in range(count):
        want = target.replies + 1
        sent = clock()
        publish(payloads[i & 1])
        deadline = sent + int(REPLY_TIMEOUT * 1e9)
        while target.replies < want:
            spin_once(timeout_sec=1.0)
            if target.replies < want and clock() > deadline:
                raise RuntimeError(f"{target.name}: no reply within {REPLY_TIMEOUT} s")
        latencies.append(clock() - sent)
        target.check(target.last, i)
    if record:
        target.seconds += (clock() - begin) / 1e9
        target.latencies_ns += latencies


def summary(target):
    values = sorted(target.latencies_ns)
    return {
        "round_trips": len(values),
        "seconds": round(target.seconds, 4),
        "round_trips_per_s": round(len(values) / target.seconds, 1),
        "p50_us": round(percentile(values, 0.50) / 1e3, 1),
        "p99_us": round(percentile(values, 0.99) / 1e3, 1),
        "mean_us": round(sum(values) / len(values) / 1e3, 1),
    }


def client_main(options):
    domain, domain_lock = common.acquire_ros_domain()
    env = dict(os.environ, **this_machine_only(domain),
               PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
    os.environ.update(this_machine_only(domain))
    bin_dir = Path(sys.executable).parent
    log = tempfile.TemporaryFile(mode="w+")
    servers = [
        start([sys.executable, __file__, "--echo"], env, log),
        start([bin_dir / "ros2", "run", "cartpole_sim", "sim", "--ros-args",
               "-r", f"__ns:={SIM_NAMESPACE}", "-p", "hold_steps:=1", "-p", "max_voltage:=5.0"],
              env, log),
    ]
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger

    from cartpole_sim import contract
    from cartpole_sim.ros_common import process
    rclpy.init(args=[])
    node = Node("latency_client")
    executor = process.make_executor()
    executor.add_node(node)
    result = None
    try:
        payloads = [contract.pack_float64(1.0), contract.pack_float64(-1.0)]
        echo_values = [1.0, -1.0]

        def check_echo(data, i):
            if contract.unpack_float64(data) != echo_values[i & 1]:
                raise RuntimeError("echo: wrong reply")

        sim_state = {"k": None}
        stamp = struct.Struct("<iI")

        def check_sim(data, i):
            sec, nanosec = stamp.unpack_from(data, 4)
            k = contract.tick_from_stamp(sec, nanosec)
            if sim_state["k"] is not None and k != sim_state["k"] + 1:
                raise RuntimeError(f"sim: tick {k} after {sim_state['k']}")
            sim_state["k"] = k

        floor = Target(node, "floor", f"{ECHO_NAMESPACE}/ping", f"{ECHO_NAMESPACE}/pong",
                       Float64, check_echo)
        sim = Target(node, "sim", f"{SIM_NAMESPACE}/cmd_voltage", f"{SIM_NAMESPACE}/joint_states",
                     JointState, check_sim)
        reset = node.create_client(Trigger, f"{SIM_NAMESPACE}/reset")

        def spin_until(predicate, what, timeout=60.0):
            deadline = time.monotonic() + timeout
            while not predicate():
                dead = [s.args for s in servers if s.poll() is not None]
                if dead or time.monotonic() > deadline:
                    log.seek(0)
                    raise RuntimeError(f"timed out waiting for {what}; servers:\n{log.read()}")
                executor.spin_once(timeout_sec=0.05)

        for target in (floor, sim):
            spin_until(lambda t=target: t.publisher.get_subscription_count() > 0
                       and t.subscription.get_publisher_count() > 0, f"{target.name} to connect")
        spin_until(reset.service_is_ready, "the sim's reset service")
        future = reset.call_async(Trigger.Request())
        spin_until(future.done, "the reset response")
        spin_until(lambda: sim.replies > 0, "the reset's first state")
        sim.check(sim.last, 0)
        for target in (floor, sim):                       # warm-up, not recorded
            run_round(executor, target, payloads, options.warmup, record=False)
        rounds = []
        for r in range(options.rounds):
            order = (floor, sim) if r % 2 == 0 else (sim, floor)
            before = {t.name: (len(t.latencies_ns), t.seconds) for t in order}
            for target in order:
                run_round(executor, target, payloads, options.round_trips)
            rounds.append({t.name: round((len(t.latencies_ns) - before[t.name][0])
                                         / (t.seconds - before[t.name][1]), 1) for t in order})
        floor_summary, sim_summary = summary(floor), summary(sim)
        ratio = sim_summary["round_trips_per_s"] / floor_summary["round_trips_per_s"]
        round_ratios = sorted(r["sim"] / r["floor"] for r in rounds)
        median_round_ratio = round_ratios[len(round_ratios) // 2]
        result = {
            "benchmark": "sim_node_latency",
            "floor": dict(floor_summary, what="bare rclpy Float64 echo (raw in, same bytes out)"),
            "sim": dict(sim_summary, what="cartpole_sim sim, lockstep, hold_steps=1"),
            "rate_ratio_sim_over_floor": round(ratio, 3),
            "median_round_rate_ratio": round(median_round_ratio, 3),
            "p50_ratio_sim_over_floor": round(sim_summary["p50_us"] / floor_summary["p50_us"], 3),
            "target_rate_ratio": TARGET_RATIO,
            "meets_target": ratio >= TARGET_RATIO,
            "rounds": options.rounds,
            "round_trips_per_round": options.round_trips,
            "per_round_rates": rounds,
            "executor": type(executor).__name__,
            "qos": {"command": "reliable keep_last 1000 volatile",
                    "state": "reliable keep_last 1000 transient_local"},
            "client": "pre-serialized Float64 publish, raw subscription",
            "machine": {"cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2),
                        "python": platform.python_version(), "platform": platform.platform()},
            "rmw": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)"),
            "unix_time": int(time.time()),
        }
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [stop(server) for server in servers]
        domain_lock.close()
    if codes != [0, 0]:
        log.seek(0)
        print(f"warning: servers exited with {codes}:\n{log.read()}", file=sys.stderr)
    return result


def print_table(result):
    rows = [("floor: rclpy Float64 echo", result["floor"]),
            ("sim node, lockstep, hold_steps=1", result["sim"])]
    print(f"{'':34} {'round trips/s':>13} {'p50 us':>8} {'p99 us':>8}")
    for label, row in rows:
        print(f"{label:34} {row['round_trips_per_s']:13.0f} {row['p50_us']:8.1f} "
              f"{row['p99_us']:8.1f}")
    verdict = "meets" if result["meets_target"] else "MISSES"
    print(f"sim / floor rate: {result['rate_ratio_sim_over_floor']:.1%} ({verdict} the "
          f"{result['target_rate_ratio']:.0%} target); p50 ratio "
          f"{result['p50_ratio_sim_over_floor']:.2f}; median of the per-round rate ratios "
          f"{result['median_round_rate_ratio']:.1%} ({result['rounds']} rounds of "
          f"{result['round_trips_per_round']})")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--round-trips", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--out", type=Path, default=RESULTS)
    options = parser.parse_args(argv)
    if options.echo:
        return echo_main()
    result = client_main(options)
    print_table(result)
    options.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = options.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(options.out)
    print(f"wrote {options.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
