"""rl_agent.recording: rosbag2-compatible MCAP writing, reading, recovery (no ROS graph needed)."""
import os
import re

import warnings

import pytest
import yaml
from ament_index_python.packages import get_package_share_directory
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from cartpole_sim.contract import JointStateCdr, pack_float64
from rl_agent.recording import recover as recover_command
from rl_agent.recording.definitions import (header_stamp_ns, message_definition,
                                            starts_with_header, type_hash)
from rl_agent.recording.format import (BagError, BagMessage, parse_qos_profiles, qos_profile,
                                       qos_profiles_yaml)
from rl_agent.recording.reader import BagReader
from rl_agent.recording.run_metadata import (read_run_metrics, run_metadata, write_epoch_fields,
                                             write_run_metadata)
from rl_agent.recording.salvage import RecordScan, flushed_messages, recover
from rl_agent.recording.topics import TopicFilter, parse_topic_list, recorder_command
from rl_agent.recording.writer import BagWriter
from rl_agent.recording.replay_node import paced

with warnings.catch_warnings():      # the module warns at import about its own future
    warnings.simplefilter("ignore", DeprecationWarning)
    from mcap_ros2.reader import read_ros2_messages

DELIMITER = "=" * 80


def msg_file(package, name):
    path = os.path.join(get_package_share_directory(package), "msg", f"{name}.msg")
    with open(path, encoding="utf-8", newline="") as handle:
        return handle.read()


def section(type_name):
    """A dependency as rosbag2 appends it: newline, 80 '=', 'MSG: pkg/Type', the file."""
    package, name = type_name.split("/")
    return f"\n{DELIMITER}\nMSG: {type_name}\n" + msg_file(package, name)


# What rosbag2 Jazzy writes, spelled out by hand: the type's own .msg file, then each
# dependency (depth first, in sorted order, each once) after its delimiter.
EXPECTED_DEFINITIONS = {
    "sensor_msgs/msg/JointState": msg_file("sensor_msgs", "JointState")
    + section("std_msgs/Header") + section("builtin_interfaces/Time"),
    "std_msgs/msg/Float64": msg_file("std_msgs", "Float64"),
    "std_msgs/msg/Float64MultiArray": msg_file("std_msgs", "Float64MultiArray")
    + section("std_msgs/MultiArrayLayout") + section("std_msgs/MultiArrayDimension"),
}


def joint_state(k=7, position=(0.25, -3.0), velocity=(1.5, 2.5), effort=(4.0, 0.0)):
    msg = JointState(name=["cart", "pole"], position=list(position), velocity=list(velocity),
                     effort=list(effort))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 2_000_000, 1_000_000_000)
    return msg


def multi_array(values, label="a,b,c"):
    msg = Float64MultiArray(data=[float(v) for v in values])
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    return msg


SAMPLES = {"sensor_msgs/msg/JointState": joint_state(),
           "std_msgs/msg/Float64": Float64(data=-1.25),
           "std_msgs/msg/Float64MultiArray": multi_array([1.0, 2.5, -3.0])}


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


# --- definitions ------------------------------------------------------------------------------

@pytest.mark.parametrize("type_name", sorted(EXPECTED_DEFINITIONS))
def test_definition_is_rosbag2s_text(type_name):
    encoding, text = message_definition(type_name)
    assert encoding == "ros2msg"
    assert text == EXPECTED_DEFINITIONS[type_name]


# The fields of a message, comparable between rclpy's and mcap_ros2's objects.
VIEWS = {
    "sensor_msgs/msg/JointState": lambda m: (
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, list(m.name),
        list(m.position), list(m.velocity), list(m.effort)),
    "std_msgs/msg/Float64": lambda m: m.data,
    "std_msgs/msg/Float64MultiArray": lambda m: (
        [(d.label, d.size, d.stride) for d in m.layout.dim], m.layout.data_offset,
        list(m.data)),
}


@pytest.mark.parametrize("type_name", sorted(EXPECTED_DEFINITIONS))
def test_mcap_ros2_decodes_with_the_definition(type_name):
    _, text = message_definition(type_name)
    schema = Schema(id=1, name=type_name, encoding="ros2msg", data=text.encode())
    decode = DecoderFactory().decoder_for("cdr", schema)
    sample, view = SAMPLES[type_name], VIEWS[type_name]
    assert view(decode(serialize_message(sample))) == view(sample)


def test_type_hash_header_and_unknown_types():
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", type_hash("sensor_msgs/msg/JointState"))
    assert type_hash("sensor_msgs/msg/JointState") != type_hash("std_msgs/msg/Float64")
    assert starts_with_header("sensor_msgs/msg/JointState")
    assert not starts_with_header("std_msgs/msg/Float64MultiArray")
    assert message_definition("no_such_pkg/msg/Thing") == ("", "")
    assert type_hash("no_such_pkg/msg/Thing") == ""
    data = serialize_message(joint_state(k=1234))
    assert header_stamp_ns(data, -1) == 1234 * 2_000_000
    assert header_stamp_ns(b"\x00\x01", -1) == -1


def test_qos_yaml_is_rosbag2s():
    text = qos_profiles_yaml([qos_profile(durability="transient_local")])
    assert text.splitlines()[:4] == ["- history: unknown", "  depth: 0",
                                     "  reliability: reliable", "  durability: transient_local"]
    assert "  deadline:\n    sec: 9223372036\n    nsec: 854775807" in text
    assert parse_qos_profiles(text) == [qos_profile(durability="transient_local")]


def test_topic_selection():
    assert parse_topic_list("[/a, b ,/c/d]") == ["/a", "/b", "/c/d"]
    assert parse_topic_list(["/x", "y"]) == ["/x", "/y"]
    assert parse_topic_list("") == []
    everything = TopicFilter()
    assert everything("/cartpole/joint_states") and not everything("/a/_hidden")
    chosen = TopicFilter(["/a"], r"/cartpole_\d+/.*")
    assert chosen("/a") and chosen("/cartpole_3/cmd_voltage") and not chosen("/b")
    with pytest.raises(ValueError, match="invalid regular expression"):
        TopicFilter(regex="(")


def test_recorder_command():
    argv = recorder_command("runs/x/run.mcap", topics=["/a", "/b"], metadata="runs/x/run.json")
    assert argv[1:4] == ["run", "rl_agent", "record"]
    assert argv[4:] == ["--ros-args", "-p", "out:=runs/x/run.mcap", "-p", "compression:=none",
                        "-p", "topics:=/a,/b", "-p", "metadata:=runs/x/run.json"]


# --- writing and reading ----------------------------------------------------------------------

def write_sample_bag(path, compression="none", messages=50, clock=None):
    """A bag with joint states, commands and metrics; returns what was written."""
    cdr = JointStateCdr()
    written = []
    with BagWriter(path, compression, clock=clock or FakeClock()) as writer:
        states = writer.add_topic("/cartpole/joint_states", "sensor_msgs/msg/JointState",
                                  [qos_profile(durability="transient_local")])
        commands = writer.add_topic("/cartpole/cmd_voltage", "std_msgs/msg/Float64")
        write_epoch_fields(writer, ["epoch", "return_mean"])
        write_run_metadata(writer, "run.json", {"algo": "trpo", "seed": 3})
        for k in range(messages):
            state = cdr.pack(k, 0.01 * k, -3.0, 0.5, -0.5, 0.1 * k)
            command = pack_float64(0.1 * k)
            writer.write(states, state, 10_000 + 2 * k, header_stamp_ns(state, None))
            writer.write(commands, command, 10_001 + 2 * k)
            written += [("/cartpole/joint_states", state), ("/cartpole/cmd_voltage", command)]
    return written


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_round_trip_in_our_reader_mcap_ros2_and_rosbags(tmp_path, compression):
    from rosbags.rosbag2 import Reader
    path = str(tmp_path / "run.mcap")
    written = write_sample_bag(path, compression)
    with BagReader(path) as reader:
        assert reader.header.profile == "ros2"
        assert reader.message_count == 100
        assert (reader.start_time, reader.end_time) == (10_000, 10_099)
        states = reader.topics["/cartpole/joint_states"]
        assert (states.type, states.message_count, states.message_encoding) == \
            ("sensor_msgs/msg/JointState", 50, "cdr")
        assert states.type_hash == type_hash("sensor_msgs/msg/JointState")
        assert states.offered_qos_profiles[0]["durability"] == "transient_local"
        got = list(reader.messages())
        assert [(m.topic, m.data) for m in got] == written
        assert got[2].publish_time == 2_000_000          # header stamp of tick 1
        assert got[3].publish_time == got[3].log_time     # no header: the log time
        run, fields = run_metadata(reader.metadata)
        assert run == {"algo": "trpo", "seed": 3} and fields == ("epoch", "return_mean")
        meta = yaml.safe_load(reader.metadata["rosbag2"]["serialized_metadata"])
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["message_count"] == 100 and meta["ros_distro"] == "jazzy"
    assert meta["duration"] == {"nanoseconds": 99}
    assert [t["message_count"] for t in meta["topics_with_message_count"]] == [50, 50]
    assert meta["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"] \
        == [qos_profile(durability="transient_local")]

    decoded = list(read_ros2_messages(path))
    assert len(decoded) == 100
    assert decoded[0].schema.name == "sensor_msgs/msg/JointState"
    assert decoded[0].schema.data.decode() == EXPECTED_DEFINITIONS["sensor_msgs/msg/JointState"]
    assert list(decoded[2].ros_msg.position) == pytest.approx([0.01, -3.0])
    assert decoded[3].ros_msg.data == pytest.approx(0.1)

    with Reader(path) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == \
            {"/cartpole/joint_states": 50, "/cartpole/cmd_voltage": 50}
        assert [(c.topic, bytes(raw)) for c, _, raw in reader.messages()] == written


def test_zstd_is_smaller(tmp_path):
    sizes = {}
    for compression in ("none", "zstd"):
        write_sample_bag(str(tmp_path / f"{compression}.mcap"), compression, messages=2000)
        sizes[compression] = os.path.getsize(tmp_path / f"{compression}.mcap")
    assert sizes["zstd"] < sizes["none"] / 3


def test_never_overwrites(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(BagError, match="exists"):
        BagWriter(str(path))
    assert path.read_bytes() == b"precious"


def test_chunks_reach_the_disk_within_the_flush_period(tmp_path):
    path = str(tmp_path / "run.mcap")
    clock = FakeClock()
    writer = BagWriter(path, clock=clock, flush_period=0.5)
    channel = writer.add_topic("/x", "std_msgs/msg/Float64")
    writer.write(channel, pack_float64(1.0), 1)
    clock.now = 0.4
    writer.flush_if_due()
    assert flushed_messages(path) == []           # the chunk is still open
    clock.now = 0.5
    writer.flush_if_due()                             # the timer's check
    assert [m.data for m in flushed_messages(path)] == [pack_float64(1.0)]
    writer.write(channel, pack_float64(2.0), 2)       # opens a chunk at 0.5 …
    clock.now = 1.0
    writer.write(channel, pack_float64(3.0), 3)       # … a write 0.5 s later flushes it
    assert len(flushed_messages(path)) == 3
    writer.abandon()


def test_read_run_metrics(tmp_path):
    path = str(tmp_path / "run.mcap")
    with BagWriter(path) as writer:
        channel = writer.add_topic("/train/metrics/epoch", "std_msgs/msg/Float64MultiArray")
        write_run_metadata(writer, "run.json", {"algo": "ppo", "seed": 1})
        for epoch in (1, 2):
            writer.write(channel, serialize_message(
                multi_array([epoch, 10.0 * epoch], "epoch,return_mean")), epoch)
    description, rows = read_run_metrics(path)
    assert description == {"algo": "ppo", "seed": 1}
    assert rows == [{"epoch": 1.0, "return_mean": 10.0}, {"epoch": 2.0, "return_mean": 20.0}]


# --- damaged bags -----------------------------------------------------------------------------

def test_reader_errors_are_one_line(tmp_path):
    cut = tmp_path / "cut.mcap"
    write_sample_bag(str(tmp_path / "whole.mcap"))
    cut.write_bytes((tmp_path / "whole.mcap").read_bytes()[:-100])
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "junk.mcap").write_bytes(b"this is not a bag at all")
    cases = {"missing.mcap": "no such file", "empty.mcap": "is empty",
             "junk.mcap": "not an MCAP file", "cut.mcap": "is cut off", ".": "directory"}
    for name, message in cases.items():
        with pytest.raises(BagError, match=message) as error:
            BagReader(str(tmp_path / name))
        assert "\n" not in str(error.value)


def killed_writer_bag(path, chunks=4, per_chunk=10):
    """A bag whose writer died: ``chunks`` flushed chunks of ``per_chunk`` messages each
    and 3 more messages never flushed. Returns (the messages in order, chunk end offsets)."""
    clock = FakeClock()
    writer = BagWriter(path, compression="zstd", clock=clock, flush_period=1.0)
    channel = writer.add_topic("/x", "std_msgs/msg/Float64")
    write_epoch_fields(writer, ["epoch"])
    ends, sent = [], []
    for i in range(chunks * per_chunk + 3):
        data = pack_float64(float(i))
        writer.write(channel, data, 1000 + i)
        sent.append(data)
        if i % per_chunk == per_chunk - 1 and len(ends) < chunks:
            clock.now += 1.0
            writer.flush_if_due()
            ends.append(os.path.getsize(path))
    writer.abandon()                         # a SIGKILL: no summary, last 3 lost
    return sent, ends


def test_recover_keeps_every_message_of_the_complete_chunks(tmp_path):
    source = str(tmp_path / "killed.mcap")
    sent, ends = killed_writer_bag(source)
    whole = open(source, "rb").read()
    assert len(whole) == ends[-1]
    # cuts: right after chunk 2, in the middle of chunk 3, 1 byte short of the end, at it
    # (the last cut only shortens the message index after chunk 4: its chunk is whole)
    for cut, kept in ((ends[1], 20), ((ends[1] + ends[2]) // 2, 20), (ends[3] - 1, 40),
                      (ends[3], 40)):
        truncated = tmp_path / f"cut{cut}.mcap"
        truncated.write_bytes(whole[:cut])
        assert len(flushed_messages(str(truncated))) == kept
        out = str(tmp_path / f"recovered{cut}.mcap")
        report = recover(str(truncated), out)
        assert (report.messages, report.topics, report.complete) == (kept, 1, False)
        with BagReader(out) as reader:
            assert [m.data for m in reader.messages()] == sent[:kept]
            assert reader.topics["/x"].message_count == kept
            assert run_metadata(reader.metadata)[1] == ("epoch",)
            assert "rosbag2" in reader.metadata
        assert len(list(read_ros2_messages(out))) == kept


def test_recover_a_complete_bag_and_its_errors(tmp_path, capsys):
    complete = str(tmp_path / "complete.mcap")
    written = write_sample_bag(complete, "zstd")
    out = str(tmp_path / "copy.mcap")
    assert recover_command.main([complete, out]) == 0
    assert "100 messages on 2 topics recovered; source complete" in capsys.readouterr().out
    with BagReader(out) as reader:
        assert [(m.topic, m.data) for m in reader.messages()] == written
    (tmp_path / "header_only.mcap").write_bytes(open(complete, "rb").read()[:5])
    for argv, message in (([complete, out], "exists"),
                          ([str(tmp_path / "nope.mcap"), str(tmp_path / "o.mcap")],
                           "no such file"),
                          ([str(tmp_path / "header_only.mcap"), str(tmp_path / "o.mcap")],
                           "not an MCAP file"),
                          ([complete], "expected 2 arguments")):
        assert recover_command.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert not os.path.exists(tmp_path / "o.mcap")
    assert not os.path.exists(tmp_path / "o.mcap.partial")


# --- replay pacing (the ROS-free part of the replay node) ---------------------------------------

def test_paced_keeps_the_recorded_spacing_scaled_by_rate():
    clock = FakeClock()
    slept = []

    def sleep(seconds):
        slept.append(round(seconds, 9))
        clock.now += seconds

    messages = [BagMessage("/x", t, t, b"") for t in (5_000_000_000, 5_500_000_000,
                                                      5_500_000_000, 7_000_000_000)]
    assert list(paced(messages, 2.0, clock, sleep)) == messages
    assert slept == [0.25, 0.75]
    slept.clear()
    assert list(paced(messages, 0.0, clock, sleep)) == messages and slept == []


CHUNK_DATA_OFFSET = 9 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8   # record head, chunk fields


def test_recover_skips_a_damaged_chunk_and_says_what_was_lost(tmp_path):
    source = str(tmp_path / "killed.mcap")
    sent, ends = killed_writer_bag(source)
    whole = bytearray(open(source, "rb").read())
    for name, position, messages in (("data", ends[0] + CHUNK_DATA_OFFSET + 3, 10),
                                     ("length", ends[0] + 5, None)):
        damaged = bytearray(whole)
        damaged[position] ^= 0xFF                # chunk 2: its compressed data or length
        path = tmp_path / f"damaged_{name}.mcap"
        path.write_bytes(damaged)
        assert [m.data for m in flushed_messages(str(path))] == sent[:10] + sent[20:40]
        out = str(tmp_path / f"recovered_{name}.mcap")
        report = recover(str(path), out)
        assert report.messages == 30 and len(report.lost) == 1, str(report)
        span = report.lost[0]
        assert (span.start, span.messages, span.first_time, span.last_time) == \
            (ends[0], messages, 1010, 1019), span
        assert span.end == ends[1] and "a chunk is damaged: " in span.reason
        assert f"; lost {'10 ' if messages else ''}messages logged 0.000–0.000 s (bytes " \
            f"{ends[0]}–{ends[1]}: a chunk is damaged" in str(report)
        with BagReader(out) as reader:
            assert [m.data for m in reader.messages()] == sent[:10] + sent[20:40]
            assert reader.damage() == []


def test_a_damaged_first_chunk_keeps_the_definitions_and_the_later_chunks(tmp_path):
    # the topics are defined outside any chunk too: damage to the chunk that also holds
    # them (the first) loses its own messages only
    source = str(tmp_path / "killed.mcap")
    sent, ends = killed_writer_bag(source)
    whole = bytearray(open(source, "rb").read())
    first_chunk = whole.index(b"zstd") - 9 - 28
    assert first_chunk < ends[0]
    whole[first_chunk + CHUNK_DATA_OFFSET + 3] ^= 0xFF
    path = tmp_path / "damaged_first.mcap"
    path.write_bytes(whole)
    assert [m.data for m in flushed_messages(str(path))] == sent[10:40]
    out = str(tmp_path / "recovered.mcap")
    report = recover(str(path), out)
    assert (report.messages, report.topics, len(report.lost)) == (30, 1, 1), str(report)
    assert (report.lost[0].messages, report.lost[0].first_time) == (10, 1000)
    scan = RecordScan(out)
    assert len(list(scan)) > 30 and scan.compression == "zstd"
    with BagReader(out) as reader:
        assert [m.data for m in reader.messages()] == sent[10:40]
        assert run_metadata(reader.metadata)[1] == ("epoch",)


def test_messages_whose_definition_was_lost_are_counted_as_lost(tmp_path):
    # a bag written the old way (definitions only inside chunks), its first chunk damaged:
    # the later chunks' messages have no channel, and the report says so
    from mcap.writer import Writer
    path = tmp_path / "old.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema("std_msgs/msg/Float64", "ros2msg", b"float64 data")
        channel = writer.register_channel("/x", "cdr", schema)
        for i in range(30):
            writer.add_message(channel, 1000 + i, pack_float64(float(i)), 1000 + i)
            if i % 10 == 9:
                writer.flush()
    data = bytearray(path.read_bytes())
    data[data.index(b"zstd") - 9 - 28 + CHUNK_DATA_OFFSET + 3] ^= 0xFF
    path.write_bytes(data)
    report = recover(str(path), str(tmp_path / "recovered.mcap"))
    assert (report.messages, len(report.lost)) == (0, 2), str(report)
    orphans = report.lost[1]
    assert (orphans.messages, orphans.first_time, orphans.last_time) == (20, 1010, 1029)
    assert "lost 20 messages" in str(report) and "definition was lost" in str(report)


def test_a_damaged_complete_bag_is_refused_by_its_readers(tmp_path):
    path = str(tmp_path / "run.mcap")
    write_sample_bag(path, "zstd")
    data = bytearray(open(path, "rb").read())
    start = data.index(b"zstd") - 9 - 28           # the first chunk's record
    data[start + CHUNK_DATA_OFFSET + 20] ^= 0xFF
    open(path, "wb").write(bytes(data))
    with BagReader(path) as reader:
        with pytest.raises(BagError, match=rf"^{re.escape(path)} is damaged: 100 messages "
                                           r"logged .* a chunk is damaged: .*; ros2 run "
                                           r"rl_agent recover .* OUT.mcap keeps the rest$"):
            reader.require_sound()
    with pytest.raises(BagError, match="is damaged"):
        read_run_metrics(path)
