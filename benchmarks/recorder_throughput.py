"""Recorder throughput at the sim's lockstep rate, and bag size per million transitions.

Lockstep: one sim (``ros2 run cartpole_sim sim``, namespace /cartpole_0) set to hold each
command for 5 ticks (the thesis's action repeat), driven from this process by the agents'
own client (``plant_client.RemotePlants``: one command, wait for its 5 states = one
transition), episodes of 2000 transitions. Rounds: without a recorder (the lockstep rate
to keep up with), then with ``ros2 run rl_agent record`` (all topics) writing a bag with
compression none and zstd. After a round the recorder is stopped with SIGINT and the bag
is read back: drops = published - recorded, per plant topic (must be 0). Figures:
recorded plant messages/s and payload MB/s over the round's wall time, bag MB/s, the
slowdown of the lockstep loop, and the bag size per million transitions.

Flood: this process publishes JointStates (raw, reliable) at fixed rates, one topic per
rate, into one recorder: the drops at each rate show where the recorder stops keeping up.

    .venv/bin/python benchmarks/recorder_throughput.py [--transitions 10000] [--quick]

Prints a table and writes benchmarks/results/recorder_throughput.json.
"""
import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common

from cartpole_sim import contract
from rl_agent.recording.topics import recorder_command

EPISODE_TRANSITIONS = 2000
HOLD_STEPS = 5
NAMESPACE = "/cartpole_0"
FLOOD_RATES = (5_000, 10_000, 20_000, 40_000)      # JointStates per second
FLOOD_SECONDS = 2.0
READY_TIMEOUT = 60.0


class Recorder:
    """``ros2 run rl_agent record`` on the benchmark's domain, log in a file."""

    def __init__(self, out, env, log, compression="none", wait_for=()):
        self.out, self.log = out, log
        with open(log, "wb") as handle:
            self.process = subprocess.Popen(
                recorder_command(str(out), compression=compression), env=env, stdout=handle,
                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self.wait_for(*wait_for)

    def wait_for(self, *topics):
        deadline = time.monotonic() + READY_TIMEOUT
        for topic in topics:
            while f"recording {topic} " not in self.log.read_text(errors="replace"):
                if self.process.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"recorder did not subscribe {topic}:\n"
                                       + self.log.read_text(errors="replace")[-2000:])
                time.sleep(0.05)

    def stop(self):
        """SIGINT (the bag is closed with its summary); the bag's
        :func:`common.audit_bag`."""
        os.killpg(self.process.pid, signal.SIGINT)
        self.process.wait(timeout=60)
        return common.audit_bag(self.out)


def wait_for_recorder(node, executor, topics, settle=1.0):
    """Until this process's graph shows the recorder on ``topics`` (a second subscriber
    besides the sim or the client), then ``settle`` s more for the DDS matching of the
    sim's writers: the benchmark measures steady recording, not the start."""
    deadline = time.monotonic() + READY_TIMEOUT
    while any(node.count_subscribers(topic) < 2 for topic in topics):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the recorder did not appear on {topics}")
        executor.spin_once(timeout_sec=0.05)
    end = time.monotonic() + settle
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


def drive(plants, transitions):
    """Lockstep transitions through the agents' client; returns (seconds, commands, states)."""
    start = time.perf_counter()
    commands = states = 0
    for t in range(transitions):
        if t % EPISODE_TRANSITIONS == 0:
            plants.reset([0])
            states += 1
        plants.advance(2.0 if (t // 50) % 2 else -2.0, HOLD_STEPS)
        commands += 1
        states += HOLD_STEPS
    return time.perf_counter() - start, commands, states


def lockstep_round(node, executor, domain, folder, compression, transitions):
    """One round on a fresh sim (no transient-local history from an earlier round):
    ``compression`` none / zstd with a recorder, ``no_recorder`` without."""
    from cartpole_sim.plant_client import RemotePlants
    topics = (f"{NAMESPACE}/joint_states", f"{NAMESPACE}/cmd_voltage")
    (folder / compression).mkdir()
    with common.SimProcesses(1, domain, folder / compression) as sims:
        sims.wait_ready()
        recorder = None
        if compression != "no_recorder":
            recorder = Recorder(folder / f"{compression}.mcap", sims.group.env,
                                folder / f"record_{compression}.log", compression, topics)
        plants = RemotePlants(node, executor, [NAMESPACE], timeout=30.0).connect()
        plants.configure("hanging", HOLD_STEPS, seed=0)
        if recorder is not None:
            wait_for_recorder(node, executor, topics)
        seconds, commands, states = drive(plants, transitions)
        plants.destroy()
        result = {"transitions": transitions, "seconds": round(seconds, 3),
                  "transitions_per_s": round(transitions / seconds, 1)}
        if recorder is None:
            return result
        recorded = recorder.stop()
    published = {f"{NAMESPACE}/cmd_voltage": commands, f"{NAMESPACE}/joint_states": states}
    got = {topic: recorded.get(topic, {"messages": 0, "bytes": 0}) for topic in published}
    drops = {topic: count - got[topic]["messages"] for topic, count in published.items()}
    messages = sum(figures["messages"] for figures in got.values())
    payload = sum(figures["bytes"] for figures in got.values())
    size = recorder.out.stat().st_size
    result.update({
        "plant_messages": messages, "drops": drops,
        "messages_per_s": round(messages / seconds, 1),
        "payload_mb_per_s": round(payload / seconds / 1e6, 3),
        "bag_mb_per_s": round(size / seconds / 1e6, 3),
        "bag_bytes": size,
        "bag_mb_per_million_transitions": round(size / transitions, 1),   # bytes/tr = MB/1e6 tr
        "other_topics": {t: f["messages"] for t, f in recorded.items() if t not in published}})
    return result


def flood(node, executor, recorder, quick):
    """JointStates at each of FLOOD_RATES on its own topic; drops per rate."""
    from sensor_msgs.msg import JointState
    cdr = contract.JointStateCdr()
    results = []
    publishers = {rate: node.create_publisher(JointState, f"/flood_{rate}",
                                              contract.STATE_QOS) for rate in FLOOD_RATES}
    recorder.wait_for(*(f"/flood_{rate}" for rate in FLOOD_RATES))
    for publisher in publishers.values():
        while publisher.get_subscription_count() < 1:
            executor.spin_once(timeout_sec=0.05)
    sent = {}
    for rate, publisher in publishers.items():
        count = int(rate * FLOOD_SECONDS * (0.25 if quick else 1.0))
        start = time.perf_counter()
        for k in range(count):
            due = start + k / rate
            while time.perf_counter() < due:
                pass
            publisher.publish(cdr.pack(k, 0.0, 0.0, 0.0, 0.0, 0.0))
        seconds = time.perf_counter() - start
        publisher.wait_for_all_acked()
        sent[rate] = (count, seconds)
    time.sleep(1.0)                        # let the recorder take what DDS delivered
    recorded = recorder.stop()
    for rate, (count, seconds) in sent.items():
        got = recorded.get(f"/flood_{rate}", {"messages": 0})["messages"]
        results.append({"target_per_s": rate, "sent": count,
                        "achieved_per_s": round(count / seconds, 1), "recorded": got,
                        "drops": count - got})
    return results


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transitions", type=int, default=10_000)
    parser.add_argument("--quick", action="store_true", help="1000 transitions, short floods")
    args = parser.parse_args()
    transitions = 1000 if args.quick else args.transitions
    domain, lock = common.acquire_ros_domain()
    rounds = {}
    with tempfile.TemporaryDirectory() as tmp, common.ros_client(domain) as (node, executor):
        for name in ("no_recorder", "none", "zstd"):
            rounds[name] = lockstep_round(node, executor, domain, Path(tmp), name, transitions)
        recorder = Recorder(Path(tmp) / "flood.mcap", common.ros_environment(domain),
                            Path(tmp) / "flood.log")
        floods = flood(node, executor, recorder, args.quick)
    lock.close()
    base = rounds["no_recorder"]["transitions_per_s"]
    rows = [[name, f"{r['transitions_per_s']:.0f}", f"{r['transitions_per_s'] / base:.2f}",
             f"{r.get('messages_per_s', 0):.0f}", f"{r.get('payload_mb_per_s', 0):.3f}",
             f"{r.get('bag_mb_per_s', 0):.3f}", str(sum(r.get("drops", {}).values())),
             f"{r.get('bag_mb_per_million_transitions', 0):.1f}"] for name, r in rounds.items()]
    common.print_table(["recorder", "transitions/s", "vs none", "msgs/s", "payload MB/s",
                        "bag MB/s", "drops", "MB/1e6 transitions"], rows)
    common.print_table(["flood target/s", "achieved/s", "sent", "recorded", "drops"],
                       [[f["target_per_s"], f"{f['achieved_per_s']:.0f}", f["sent"],
                         f["recorded"], f["drops"]] for f in floods])
    zero_drops = all(not any(r.get("drops", {}).values()) for r in rounds.values())
    common.write_results("recorder_throughput", {
        "benchmark": "recorder_throughput", "hold_steps": HOLD_STEPS,
        "what": "one sim in lockstep driven by plant_client.RemotePlants in this process; "
                "ros2 run rl_agent record (all topics) in its own process; a transition = "
                f"1 command + {HOLD_STEPS} joint states",
        "lockstep": rounds, "zero_drops_at_lockstep_rate": zero_drops, "flood": floods,
        "notes": "drops = published - recorded per plant topic. The recorder queues up to "
                 "100000 messages per topic and catches up on stop, so drops are losses in "
                 "DDS: a recorder process starved of CPU for longer than the publisher's "
                 "keep-last history (1000) plus the shared-memory port queue (512) covers "
                 "misses samples that reliability cannot resend any more.",
        "command": " ".join([".venv/bin/python benchmarks/recorder_throughput.py"]
                            + sys.argv[1:])})
    return 0


if __name__ == "__main__":
    sys.exit(main())
