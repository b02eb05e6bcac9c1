"""ROS 2 bags as MCAP files (DESIGN §7): what every part of the format shares, no rclpy.

A bag written here is what rosbag2's MCAP storage plugin (ROS 2 Jazzy) writes:

- profile ``ros2``; one schema per message type, named like ``sensor_msgs/msg/JointState``,
  encoding ``ros2msg``, data the complete definition text that rosbag2 builds from the
  ``.msg`` files installed under ``share/<pkg>/msg/`` (``definitions``);
- one channel per topic, message encoding ``cdr`` (the bytes as published), channel
  metadata ``offered_qos_profiles`` (the publishers' QoS as rosbag2's YAML, here) and
  ``topic_type_hash`` (``RIHS01_…``, from ``share/<pkg>/msg/<Type>.json``);
- a metadata record ``rosbag2`` {``serialized_metadata``: rosbag2's BagMetadata YAML,
  version 9}, written when the bag is closed, like rosbag2 does;
- chunked (1 MiB), optionally zstd-compressed, each chunk followed by its message indexes,
  and a summary (schemas, channels, statistics, chunk and metadata indexes) at the end.

One module per concern, as the mcap and rosbag2_py libraries split them: this one (the
records and QoS YAML), ``definitions`` (message definitions and type hashes), ``writer``,
``reader`` and ``salvage`` (cut-off bags). What a training run puts into a bag is the
agent's business: ``rl_agent.recording.run_metadata``.
"""
import os
from dataclasses import dataclass, field
from typing import List

import yaml

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
ROS_DISTRO = "jazzy"
ROSBAG2_METADATA_VERSION = 9          # rosbag2 Jazzy's BagMetadata version
ROSBAG2_RECORD = "rosbag2"
INFINITE_DURATION_NS = 9_223_372_036_854_775_807     # RMW_DURATION_INFINITE


class BagError(Exception):
    """A bag that cannot be opened, written or salvaged; the message is one line."""


@dataclass
class TopicRecord:
    """A channel of a bag: topic, type, encodings, offered QoS, type hash, message count."""

    name: str
    type: str
    channel_id: int = 0
    message_encoding: str = MESSAGE_ENCODING
    offered_qos_profiles: List[dict] = field(default_factory=list)
    type_hash: str = ""
    message_count: int = 0


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag: topic, times (ns since the epoch) and the serialized bytes."""

    topic: str
    log_time: int
    publish_time: int
    data: bytes


def check_file(path):
    if not os.path.exists(path):
        raise BagError(f"{path}: no such file")
    if os.path.isdir(path):
        raise BagError(f"{path} is a directory, not an MCAP bag file")
    if os.path.getsize(path) == 0:
        raise BagError(f"{path} is empty (0 bytes)")


def first_line(error):
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


# --- QoS as rosbag2 writes it ---------------------------------------------------------------

def duration_yaml(nanoseconds):
    """rosbag2's {sec, nsec} of a duration in nanoseconds."""
    sec, nsec = divmod(int(nanoseconds), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def qos_profile(history="unknown", depth=0, reliability="reliable", durability="volatile",
                deadline=INFINITE_DURATION_NS, lifespan=INFINITE_DURATION_NS,
                liveliness="automatic", liveliness_lease_duration=INFINITE_DURATION_NS,
                avoid_ros_namespace_conventions=False):
    """One offered QoS profile as rosbag2 (metadata version 9) writes it: policies by
    their rmw names (``keep_last``, ``reliable``, ``transient_local``…), durations in ns."""
    return {"history": history, "depth": int(depth), "reliability": reliability,
            "durability": durability, "deadline": duration_yaml(deadline),
            "lifespan": duration_yaml(lifespan), "liveliness": liveliness,
            "liveliness_lease_duration": duration_yaml(liveliness_lease_duration),
            "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions)}


class _RosbagYamlDumper(yaml.SafeDumper):
    """Block style with sequences indented inside mappings and no aliases, like yaml-cpp."""

    def ignore_aliases(self, data):
        return True

    def increase_indent(self, flow=False, indentless=False):
        return super().increase_indent(flow, False)


def dump_yaml(value):
    return yaml.dump(value, Dumper=_RosbagYamlDumper, sort_keys=False,
                     default_flow_style=False, allow_unicode=True).rstrip("\n")


def qos_profiles_yaml(profiles):
    """The ``offered_qos_profiles`` channel metadata: the YAML list rosbag2 writes."""
    return dump_yaml([dict(p) for p in profiles])


def parse_qos_profiles(text):
    """The list of profile dicts of an ``offered_qos_profiles`` value ([] if unreadable)."""
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return []
    return [p for p in profiles if isinstance(p, dict)] if isinstance(profiles, list) else []
