"""Bad messages on every subscribed topic (issue 13 §2): each node runs as a real process,
gets truncated CDR (every length of a valid message), garbage, sequences claiming huge
sizes, typed messages with extreme values and wrong sizes, and a flood; it must stay up,
answer its normal client exactly, and report what it refused (cartpole_sim.ros_common.
refusals: exact counts where QoS is reliable and we wait, at most what was sent in a
flood), with its memory bounded. One process per node, all its cases against it.

Fast DDS pads a sample to a multiple of 4 bytes on the wire with bytes of its own (a
9-byte Float64 arrives as 12, its double partly unknown); a 0-byte sample published
between processes never arrives, and a writer that publishes one, or a burst of samples
whose lengths are not multiples of 4, stalls for good (the node and other writers are
unaffected). So exact counts are asserted for cuts at multiples of 4 and for other cuts
sent one at a time; such bursts come from a writer of their own, in the flood."""
import math
import re
import struct
import time

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, UInt8MultiArray
from std_srvs.srv import Trigger

from cartpole_sim import contract, physics
from cartpole_sim.ros_common.process import JobError
from cartpole_sim.ros_common.refusals import MALFORMED_CDR, RefusalCounter
from conftest import wait_for
from intrinsic_reward import protocol
from intrinsic_reward.methods import IntrinsicRewarder
from rl_agent.intrinsic_ros import RosIntrinsic
from rl_agent.recording.definitions import header_stamp_ns
from test_bridge_ros import BridgeClient, start_bridge, start_device

CDR_LE = b"\x00\x01\x00\x00"
RSS_GROWTH_LIMIT_KB = 64 * 1024          # a flood may not grow a node by more than this
FLOOD = 3000                             # samples published as fast as possible


def truncations(data, aligned=True):
    """The proper prefixes of ``data`` whose length is (``aligned``) or is not a multiple
    of 4, the empty one left out."""
    return [data[:n] for n in range(1, len(data)) if (n % 4 == 0) == aligned]


def malformed(samples, msg_type):
    """How many of ``samples`` (multiples of 4 bytes: as they arrive) are no ``msg_type``."""
    def fails(sample):
        assert len(sample) % 4 == 0
        try:
            deserialize_message(sample, msg_type)
        except RuntimeError:
            return True
        return False
    return sum(map(fails, samples))


def garbage(count, seed=0):
    """``count`` random byte strings after a little-endian CDR header."""
    rng = np.random.default_rng(seed)
    return [CDR_LE + rng.bytes(4 * int(n)) for n in rng.integers(1, 50, count)]


# sequences whose length field claims far more than the sample holds (a reader that
# allocated by the claim would take gigabytes)
HUGE_CLAIMS = [CDR_LE + struct.pack("<I", n) + bytes(12) for n in (0x0FFFFFFF, 0xFFFFFFFF)] + \
    [CDR_LE + struct.pack("<III", 0, 0, n) + bytes(8) for n in (0x0FFFFFFF, 0x7FFFFFFF)]


def rss_kb(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def refused(process, topic, total, exact=True):
    """The counts by reason of the node's refusal line for ``topic`` once it says
    ``total`` (``exact``) or at least ``total`` refused messages."""
    pattern = re.compile(rf"refused (\d+) message\(s\) on {re.escape(topic)} so far "
                         r"\(([^)]*)\)")

    def counted():
        lines = pattern.findall(process.output())
        if lines and (int(lines[-1][0]) == total if exact else int(lines[-1][0]) >= total):
            return {reason: int(n) for reason, n in
                    (part.rsplit(" ", 1) for part in lines[-1][1].split(", "))}
        return None

    return wait_for(counted, message=f"{process.label} saying {total} refused on {topic}; "
                                     f"output:\n{process.output()[-2000:]}")


def test_refusal_counter_says_a_burst_once_a_period_with_every_count():
    lines, now = [], [0.0]
    counter = RefusalCounter("/t", lines.append, then="dropped", clock=lambda: now[0])
    for _ in range(5):
        counter.refuse(MALFORMED_CDR, "3 bytes")
    counter.refuse("header", "seed nan")
    assert lines == ["refused 1 message(s) on /t so far (malformed CDR 1); the last: "
                     "malformed CDR (3 bytes); dropped"]
    now[0] = 0.5
    counter.say_if_due()
    assert len(lines) == 1
    now[0] = 1.0
    counter.say_if_due()
    counter.say_if_due()
    assert lines[1:] == ["refused 6 message(s) on /t so far (malformed CDR 5, header 1); the "
                         "last: header (seed nan); dropped"]
    assert counter.total == 6 and counter.counts == {MALFORMED_CDR: 5, "header": 1}


def test_the_recorder_takes_any_bytes():
    """The recorder writes samples as they came and only reads a header's stamp: every
    truncation and garbage is safe for it (a short one gets the log time)."""
    data = contract.JointStateCdr().pack(1234, 0.1, 0.2, 0.3, 0.4, 0.5)
    assert header_stamp_ns(data, -1) == 2_468_000_000
    for sample in truncations(data) + truncations(data, False) + garbage(50) + HUGE_CLAIMS:
        stamp = header_stamp_ns(sample, -1)
        assert stamp == -1 or stamp >= 0


class PlantLink:
    """The test's raw side of a plant: commands as bytes, states decoded."""

    def __init__(self, ros_node, namespace="/cartpole"):
        self.rt = ros_node("bad_commands")
        self.codec = contract.JointStateCdr()
        self.states = []
        self.rt.node.create_subscription(JointState, f"{namespace}/joint_states",
                                         lambda data: self.states.append(
                                             self.codec.unpack(data)),
                                         contract.STATE_QOS, raw=True)
        self.pub = self.rt.node.create_publisher(Float64, f"{namespace}/cmd_voltage",
                                                 contract.COMMAND_QOS)
        self.reset_client = self.rt.node.create_client(Trigger, f"{namespace}/reset")

    def send(self, data):
        """Publish one command (bytes) and wait for the state it makes."""
        count = len(self.states)
        self.pub.publish(data)
        self.rt.spin_until(lambda: len(self.states) > count, message="a state")
        return self.states[-1]


def test_the_sim_refuses_and_counts_bad_commands_and_survives_a_flood(ros_launch, ros_node):
    sim = ros_launch("cartpole_sim", "sim", label="sim")
    sim.wait_for_output("ready:")
    link = PlantLink(ros_node)
    link.rt.wait_for_subscribers(link.pub)
    response = link.rt.call(link.reset_client, Trigger.Request())
    assert response.success, response.message
    link.rt.spin_until(lambda: link.states, message="the first state")
    topic = "/cartpole/cmd_voltage"
    valid = contract.pack_float64(1.0)
    cut = [valid[:n] for n in range(1, 9)]    # arriving as 4 or 8 bytes: no double
    for data in cut:
        assert link.send(data)[2] == 0.0      # 0 V applied
    for value, applied in ((math.nan, 0.0), (math.inf, 0.0), (-math.inf, 0.0),
                           (1e308, 5.0), (-1e308, -5.0), (5e-324, 5e-324), (-0.0, -0.0)):
        assert link.send(contract.pack_float64(value))[2] == applied
    signalling_nan = CDR_LE + struct.pack("<Q", 0x7FF0000000000001)
    assert link.send(signalling_nan)[2] == 0.0
    assert refused(sim, topic, len(cut) + 4) == {MALFORMED_CDR: len(cut), "non-finite": 4}
    for data in truncations(valid[:12], False)[-3:]:      # 9-11 bytes: a double, padded
        assert abs(link.send(data)[2]) <= 5.0 or math.isnan(link.states[-1][2])
    # a flood: far beyond the ~1500 commands/s a lockstep agent sends
    before = rss_kb(sim.pid)
    for i in range(FLOOD):
        link.pub.publish(b"\x00\x01\x00\x00" if i % 2 else valid)
    link.rt.spin_for(2.0)
    counts = refused(sim, topic, len(cut) + 5, exact=False)
    assert counts[MALFORMED_CDR] <= len(cut) + FLOOD // 2
    assert rss_kb(sim.pid) - before < RSS_GROWTH_LIMIT_KB
    # and then it serves its commander exactly
    response = link.rt.call(link.reset_client, Trigger.Request())
    first_tick = contract.reset_tick(response.message)
    link.rt.spin_until(lambda: link.states[-1][0] == first_tick, message="the reset's state")
    _, state, _ = link.states[-1]
    assert link.send(contract.pack_float64(1.5)) == (
        first_tick + 1, physics.cartpole_tick(*state, 1.5, physics.cartpole_params()), 1.5)
    assert sim.alive and "Traceback" not in sim.output()


def test_the_bridge_refuses_and_counts_bad_commands(ros_launch, ros_node, tmp_path):
    _, port, _ = start_device(ros_launch, tmp_path)
    bridge = start_bridge(ros_launch, port)
    bridge.wait_for_output("ready:")
    client = BridgeClient(ros_node)
    client.wait_for_states()
    topic = "/cartpole/cmd_voltage"
    cut = [contract.pack_float64(1.0)[:n] for n in range(1, 9)]   # arriving as 4 or 8 bytes
    too_short = len(cut)
    for data in cut + [contract.pack_float64(v) for v in (math.nan, math.inf)]:
        client.pub.publish(data)
        client.rt.spin_for(0.01)
    assert refused(bridge, topic, too_short + 2) == {MALFORMED_CDR: too_short, "non-finite": 2}
    before = rss_kb(bridge.pid)
    for i in range(FLOOD):
        client.pub.publish(cut[i % too_short])
    client.rt.spin_for(2.0)
    refused(bridge, topic, too_short + 3, exact=False)
    assert rss_kb(bridge.pid) - before < RSS_GROWTH_LIMIT_KB
    assert client.estop(True).success and client.estop(False).success
    client.rt.spin_until(lambda: client.diagnostics and int(
        client.status_values()["refused_commands"]) > too_short + 2,
        message="the refusals in /diagnostics")
    values = client.status_values()
    assert int(values["refused_non_finite"]) == 2
    assert int(values["refused_malformed_cdr"]) == int(values["refused_commands"]) - 2
    assert bridge.alive and "Traceback" not in bridge.output()


RUN = 777


def _transitions(batch_id, obs_size=1, rows=1, header=(), run=RUN):
    """A valid batch, then the ``header`` fields (a dict by name) replaced."""
    rng = np.random.default_rng(batch_id)
    msg = protocol.pack_transitions(batch_id, run, "prediction_error",
                                    rng.normal(size=(rows, obs_size)), rng.normal(size=(rows, 1)),
                                    rng.normal(size=(rows, obs_size)), rng.normal(size=rows),
                                    0.5, 3, False)
    for name, value in dict(header).items():
        msg.data[protocol.TRANSITIONS_HEADER.index(name)] = value
    return msg


BAD_HEADERS = [{name: value} for name in protocol.TRANSITIONS_HEADER if name != "scale"
               for value in (math.nan, math.inf, -1.0, 0.5, 1e300, 2.0 ** 64)] + \
    [{"obs_size": protocol.MAX_FEATURES + 1}, {"act_size": 0}, {"normalise": 2.0},
     {"scale": math.nan}, {"scale": -math.inf}]


def test_the_im_node_refuses_and_counts_bad_batches_and_goes_on(ros_launch, ros_node):
    node = ros_launch("intrinsic_reward", "node", label="im")
    node.wait_for_output("ready:")
    client = ros_node("bad_batches", namespace="/train")
    answers = []
    publisher = client.node.create_publisher(Float64MultiArray, "/train/transitions", 100)
    client.node.create_subscription(Float64MultiArray, "/train/rewards", answers.append, 100)
    states = client.node.create_publisher(UInt8MultiArray, "/train/intrinsic_state", 100)
    replies = []
    client.node.create_subscription(UInt8MultiArray, "/train/intrinsic_state_reply",
                                    replies.append, 100)
    client.wait_for_subscribers(publisher)
    client.wait_for_subscribers(states)
    client.wait_for_publishers("/train/rewards")

    def publish_all(pub, samples, topic, total):
        """Publish in bursts the queues hold (waiting until the node counted each); the
        counts once it said ``total``."""
        for start in range(0, len(samples), 50):
            for sample in samples[start:start + 50]:
                pub.publish(sample)
            refused(node, topic, total - len(samples) + len(samples[:start + 50]))
        return refused(node, topic, total)

    # malformed CDR: never reaches the callback, counted
    good = serialize_message(_transitions(0))
    raw = truncations(good) + garbage(40) + HUGE_CLAIMS
    before = rss_kb(node.pid)
    unreadable = malformed(raw, Float64MultiArray)
    assert unreadable >= len(raw) - 2    # a too long dims sequence reads as none: no header
    counts = publish_all(publisher, raw, "/train/transitions", len(raw))
    assert counts == {MALFORMED_CDR: unreadable, "header": len(raw) - unreadable}
    so_far = counts
    # typed batches with bad headers, wrong sizes, NaN: each answered with an error
    bad = [_transitions(1, header=fields) for fields in BAD_HEADERS]
    short = _transitions(2, rows=2)
    short.data = short.data[:-1]
    empty = _transitions(3)
    empty.data = empty.data[:len(protocol.TRANSITIONS_HEADER)]
    bad += [short, empty, Float64MultiArray(data=[1.0, 2.0]), Float64MultiArray()]
    answers.clear()
    for msg in bad:
        publisher.publish(msg)
        client.spin_for(0.01)
    # (>=: the answers to the two HUGE_CLAIMS read as empty batches may come in late)
    client.spin_until(lambda: len(answers) >= len(bad), message="an error per bad batch")
    assert all(a.layout.dim[0].label.startswith(protocol.ERROR_PREFIX) for a in answers)
    counts = refused(node, "/train/transitions", len(raw) + len(bad))
    new = {reason: n - so_far.get(reason, 0) for reason, n in counts.items()}
    # BAD_HEADERS but the two NaN/inf scales, then 2 too short for a header, 2 wrong widths
    assert new == {MALFORMED_CDR: 0, "header": len(BAD_HEADERS) - 2 + 2, "rows": 2,
                   "non-finite": 2}
    # the state topic: malformed CDR counted, a bad label counted (no reply)
    state_raw = truncations(serialize_message(protocol.pack_state_request("get", RUN, 0)))
    assert malformed(state_raw, UInt8MultiArray) == len(state_raw)
    bad_label = UInt8MultiArray(layout=protocol.pack_state_request("get", RUN, 0).layout)
    bad_label.layout.dim[0].label = "get run=x"
    publish_all(states, state_raw + [serialize_message(bad_label)],
                "/train/intrinsic_state", len(state_raw) + 1)
    # a flood of malformed samples, and a writer that stalls itself (see the module doc)
    vandal = client.node.create_publisher(Float64MultiArray, "/train/transitions", 100)
    client.wait_for_subscribers(vandal)
    unaligned = truncations(good, aligned=False)
    for i in range(FLOOD):
        publisher.publish(raw[i % len(raw)])
        vandal.publish(unaligned[i % len(unaligned)])
    client.spin_for(2.0)
    refused(node, "/train/transitions", len(raw) + len(bad) + 1, exact=False)
    assert rss_kb(node.pid) - before < RSS_GROWTH_LIMIT_KB
    # and then a good batch gets exactly the in-process rewards, and its state a reply (a
    # new run: the vandal's cuts of a last double arrive whole, a batch of run RUN)
    batch = _transitions(5, obs_size=4, rows=8, run=RUN + 1)
    publisher.publish(batch)
    answer = client.spin_until(lambda: next((a for a in answers if protocol.rewards_ids(a) ==
                                             (5, RUN + 1)), None), message="the rewards")
    unpacked = protocol.unpack_transitions(batch)
    r_ex, r_im, _ = protocol.unpack_rewards(answer, 8)
    expected, _ = IntrinsicRewarder("prediction_error", 4, 1, seed=3)(
        unpacked["obs"], unpacked["actions"], unpacked["next_obs"], unpacked["r_ex"], 0.5)
    np.testing.assert_array_equal(r_im, expected)
    states.publish(protocol.pack_state_request("get", RUN + 1, 9))
    client.spin_until(lambda: any(protocol.state_reply_ids(r) == (RUN + 1, 9) for r in replies),
                      message="the state reply")
    assert node.alive and "Traceback" not in node.output()


def test_the_im_node_refuses_bad_model_states_and_keeps_a_live_runs_model(
        ros_launch, ros_node):
    import io

    import torch
    from intrinsic_reward.runs import MAX_RUNS
    node = ros_launch("intrinsic_reward", "node", label="im")
    node.wait_for_output("ready:")
    client = ros_node("bad_states", namespace="/train")
    answers, replies = [], []
    publisher = client.node.create_publisher(Float64MultiArray, "/train/transitions", 100)
    client.node.create_subscription(Float64MultiArray, "/train/rewards", answers.append, 100)
    states = client.node.create_publisher(UInt8MultiArray, "/train/intrinsic_state", 100)
    client.node.create_subscription(UInt8MultiArray, "/train/intrinsic_state_reply",
                                    replies.append, 100)
    client.wait_for_subscribers(publisher)
    client.wait_for_subscribers(states)
    client.wait_for_publishers("/train/rewards")
    client.wait_for_publishers("/train/intrinsic_state_reply")

    def answer_to(batch):
        publisher.publish(batch)
        ids = protocol.rewards_ids(batch)
        return client.spin_until(lambda: next((a for a in answers if protocol.rewards_ids(a)
                                               == ids), None), message=f"the answer {ids}")

    def set_state(run, request, payload):
        states.publish(protocol.pack_state_request("set", run, request, payload))
        reply = client.spin_until(lambda: next((r for r in replies if protocol.state_reply_ids(r)
                                                == (run, request)), None), message="a reply")
        with pytest.raises(protocol.ProtocolError) as error:
            protocol.unpack_state_reply(reply)
        return str(error.value)

    def saved(value):
        buffer = io.BytesIO()
        torch.save(value, buffer)
        return buffer.getvalue()

    reference = IntrinsicRewarder("prediction_error", 4, 1, seed=3)

    def expected(batch):
        unpacked = protocol.unpack_transitions(batch)
        return reference(unpacked["obs"], unpacked["actions"], unpacked["next_obs"],
                         unpacked["r_ex"], 0.5)[0]

    live = _transitions(0, obs_size=4, rows=8)
    np.testing.assert_array_equal(protocol.unpack_rewards(answer_to(live), 8)[1], expected(live))
    # a set of the live run, a tensor, garbage: refused with a reason, nothing changes
    assert "has a model already" in set_state(RUN, 0, saved(reference.state_dict()))
    assert "not a model's state dict" in set_state(RUN + 1, 1, saved(torch.zeros(3)))
    assert "unreadable state" in set_state(RUN + 2, 2, b"\x00garbage")
    # a state dict of other shapes: the run's first batch is answered with an error
    other = IntrinsicRewarder("prediction_error", 2, 1, seed=3)
    states.publish(protocol.pack_state_request("set", RUN + 3, 3, saved(other.state_dict())))
    client.spin_until(lambda: any(protocol.state_reply_ids(r) == (RUN + 3, 3) for r in replies),
                      message="the set's reply")
    with pytest.raises(protocol.ProtocolError, match="does not fit the model"):
        protocol.unpack_rewards(answer_to(_transitions(1, obs_size=4, rows=8, run=RUN + 3)), 8)
    # a flood of foreign run ids: those past the node's capacity are refused, the live run
    # keeps its model (its next batch gets what one model that learnt both batches gives)
    capacity = 0
    for k in range(MAX_RUNS + 8):
        try:
            protocol.unpack_rewards(answer_to(_transitions(2, run=10_000 + k)), 1)
        except protocol.ProtocolError as error:
            assert "a new run waits until one is idle" in str(error), error
            capacity += 1
    assert capacity == 9                     # the live run and 31 foreign ones fit
    second = _transitions(3, obs_size=4, rows=8)
    np.testing.assert_array_equal(protocol.unpack_rewards(answer_to(second), 8)[1],
                                  expected(second))
    assert node.alive and "Traceback" not in node.output()


class FakeImNode:
    """An IM node of the test that answers each batch with ``answer(batch) -> [msgs]``."""

    def __init__(self, rt, answer):
        from rclpy.node import Node
        self.node = Node("fake_im", namespace="/train", context=rt.context)
        rt.executor.add_node(self.node)
        self.answer = answer
        self.rewards = self.node.create_publisher(Float64MultiArray, "/train/rewards", 100)
        self.node.create_subscription(Float64MultiArray, "/train/transitions", self.on_batch,
                                      100)
        # the state topics only need to be there for RosIntrinsic.connect
        self.node.create_publisher(UInt8MultiArray, "/train/intrinsic_state_reply", 100)
        self.node.create_subscription(UInt8MultiArray, "/train/intrinsic_state", len, 100)

    def on_batch(self, msg):
        for reply in self.answer(protocol.unpack_transitions(msg)):
            self.rewards.publish(reply)


def _answer(batch, rows=None, run=None, label=protocol.REWARDS_LABEL, r_ex=None):
    r_ex = batch["r_ex"] if r_ex is None else r_ex
    rows = len(r_ex) if rows is None else rows
    values = np.zeros(rows)
    msg = protocol.pack_rewards(batch["batch_id"], batch["run_id"] if run is None else run,
                                np.resize(r_ex, rows), values, values)
    msg.layout.dim[0].label = label
    return msg


BAD_ANSWERS = [
    (lambda b: [_answer(b, rows=len(b["r_ex"]) - 1)], "an answer of 6 values for 3 rows"),
    (lambda b: [_answer(b, rows=len(b["r_ex"]) + 1)], "an answer of 12 values for 3 rows"),
    (lambda b: [_answer(b, label="weights")], "an answer labelled 'weights', not 'rewards'"),
    (lambda b: [protocol.pack_error(b["batch_id"], b["run_id"], "too tired")],
     "refused: too tired"),
    (lambda b: [_answer(b, r_ex=b["r_ex"] + 1)], "the answer's r_ex are not the batch's"),
    # another run's answer and one without ids are skipped, then the real one is taken
    (lambda b: [_answer(b, run=b["run_id"] + 1), Float64MultiArray(data=[math.nan]),
                _answer(b)], None),
]


@pytest.mark.parametrize("reply, error", BAD_ANSWERS)
def test_bad_answers_of_the_im_node_give_one_clear_error(ros_node, reply, error):
    rt = ros_node("train", namespace="/")
    fake = FakeImNode(rt, reply)
    source = RosIntrinsic(rt.node, rt.executor, "prediction_error", 1, 1, timeout=10.0)
    source.connect()
    rt.wait_for_subscribers(fake.rewards)
    batch = (np.zeros((3, 1)), np.zeros((3, 1)), np.ones((3, 1)), np.arange(3.0))
    try:
        if error is None:
            r_im, _, _ = source.augment(*batch)
            np.testing.assert_array_equal(r_im, np.zeros(3))
            assert source.refusals.counts == {"no ids": 1}
            return
        with pytest.raises(JobError) as raised:
            source.augment(*batch)
        assert str(raised.value).startswith(f"intrinsic reward node, batch 0: {error}")
    finally:
        rt.executor.remove_node(fake.node)
        fake.node.destroy_node()


def test_the_agent_counts_malformed_answers(ros_node):
    rt = ros_node("train", namespace="/")
    fake = FakeImNode(rt, lambda b: [_answer(b)])
    source = RosIntrinsic(rt.node, rt.executor, "prediction_error", 1, 1, timeout=10.0)
    source.connect()
    raw = truncations(serialize_message(Float64MultiArray(
        layout=protocol.pack_rewards(0, 0, [1.0], [1.0], [1.0]).layout, data=[0.0, 1.0])))
    assert malformed(raw, Float64MultiArray) == len(raw)
    for sample in raw:
        fake.rewards.publish(sample)
    rt.spin_until(lambda: source.refusals.total == len(raw), message="the refusals")
    assert source.refusals.counts == {MALFORMED_CDR: len(raw)}
    source.augment(np.zeros((3, 1)), np.zeros((3, 1)), np.ones((3, 1)), np.arange(3.0))
    rt.executor.remove_node(fake.node)
    fake.node.destroy_node()


def test_the_train_nodes_plants_refuse_and_count_states_that_are_no_cart_pole(ros_node):
    """Bytes that reached a RemotePlants' inbox: every truncation of a state, garbage, a
    stamp off the tick grid; each refused and counted, the good state after them taken."""
    from cartpole_sim.plant_client import RemotePlants
    rt = ros_node("train", namespace="/")
    plants = RemotePlants(rt.node, rt.executor, ["/nobody"])
    good = serialize_message(contract.make_joint_state(7, (0.1, 0.2, 0.3, 0.4), 1.0))
    off_grid = contract.make_joint_state(8, (0.0,) * 4, 0.0)
    off_grid.header.stamp.nanosec += 1000            # 1 µs off plant time
    bad = truncations(good) + garbage(20) + [serialize_message(off_grid)]
    plants._inbox[0].extend(bad + [good])
    assert plants._collect(0, 1)
    assert plants._pending[0] == [(0.1, 0.2, 0.3, 0.4)]
    counts = plants._refusals[0].counts
    assert sum(counts.values()) == len(bad) and counts[MALFORMED_CDR] >= len(truncations(good))
    plants.destroy()


def test_the_train_nodes_plants_refuse_bad_states_published_over_dds_and_a_flood(ros_node):
    """The same over DDS: raw samples published on a plant's joint_states (truncations,
    garbage, huge claimed sizes, a stamp off the grid), then a flood of 10 × the plant's
    500 Hz for 2 s: each delivered sample refused and counted, no allocation driven by a
    claimed size, the next good state taken."""
    import resource

    from cartpole_sim.plant_client import RemotePlants
    rt = ros_node("train", namespace="/")
    plants = RemotePlants(rt.node, rt.executor, ["/vandalised"])
    vandal = ros_node("vandal", namespace="/")
    publisher = vandal.node.create_publisher(JointState, "/vandalised/joint_states",
                                             contract.STATE_QOS)
    rt.wait_for_subscribers(publisher)
    good = serialize_message(contract.make_joint_state(7, (0.1, 0.2, 0.3, 0.4), 1.0))
    off_grid = contract.make_joint_state(8, (0.0,) * 4, 0.0)
    off_grid.header.stamp.nanosec += 1000
    bad = truncations(good) + garbage(20) + HUGE_CLAIMS + [serialize_message(off_grid)]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for sample in bad:
        publisher.publish(sample)
    publisher.publish(good)
    rt.spin_until(lambda: plants._collect(0, 1), message="the good state")
    assert plants._pending[0] == [(0.1, 0.2, 0.3, 0.4)]
    refused = sum(plants._refusals[0].counts.values())
    assert refused >= len(bad) - 4, plants._refusals[0].counts   # DDS may drop a few
    # a flood at 10 × 500 Hz for 2 s, paced, malformed throughout
    start, sent = time.monotonic(), 0
    while sent < 10_000:
        if sent < (time.monotonic() - start) * 5000:
            publisher.publish(bad[sent % len(bad)])
            sent += 1
        rt.executor.spin_once(timeout_sec=0)
        plants._collect(0, 2)
    rate = sent / (time.monotonic() - start)
    publisher.publish(serialize_message(contract.make_joint_state(9, (0.5,) * 4, 0.0)))
    rt.spin_until(lambda: plants._collect(0, 2), message="the state after the flood")
    assert plants._pending[0][-1] == (0.5,) * 4
    assert rate > 4000, rate
    flood = sum(plants._refusals[0].counts.values()) - refused
    assert flood >= 0.5 * sent, (flood, sent)          # keep-last may drop some, none crash
    grew_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grew_kb < RSS_GROWTH_LIMIT_KB, grew_kb
    plants.destroy()
