"""ROS 2 bags as MCAP files, without rclpy: writing, reading, salvaging (DESIGN §7).

A bag written here is what rosbag2's MCAP storage plugin (ROS 2 Jazzy) writes:

- profile ``ros2``; one schema per message type, named like ``sensor_msgs/msg/JointState``,
  encoding ``ros2msg``, data the complete definition text that rosbag2 builds from the
  ``.msg`` files installed under ``share/<pkg>/msg/`` (:func:`message_definition`);
- one channel per topic, message encoding ``cdr`` (the bytes as published), channel
  metadata ``offered_qos_profiles`` (the publishers' QoS as rosbag2's YAML) and
  ``topic_type_hash`` (``RIHS01_…``, from ``share/<pkg>/msg/<Type>.json``);
- a metadata record ``rosbag2`` {``serialized_metadata``: rosbag2's BagMetadata YAML,
  version 9}, written when the bag is closed, like rosbag2 does;
- chunked (1 MiB), optionally zstd-compressed, each chunk followed by its message indexes,
  and a summary (schemas, channels, statistics, chunk and metadata indexes) at the end.

A writer finishes a chunk and flushes (and fsyncs) it at least every
:data:`FLUSH_PERIOD_SEC` (:meth:`BagWriter.flush_if_due`), so a writer killed at any
moment leaves a file whose complete chunks hold everything up to the last flush.
:func:`recover` rewrites such a file into a complete bag (what ``mcap recover`` does);
:class:`RecordScan` reads it as it is. Our own metadata records: ``quanser_im``
{``epoch_fields``: JSON list} and ``quanser_im.run`` {``source``, ``content``: the run's
description as JSON}, see :func:`run_metadata`.
"""
import functools
import json
import os
import re
import struct
import time
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional

import yaml
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC, CompressionType, Writer

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
ROS_DISTRO = "jazzy"
ROSBAG2_METADATA_VERSION = 9          # rosbag2 Jazzy's BagMetadata version
LIBRARY = "quanser_im rl_agent.bag"
COMPRESSIONS = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD}
CHUNK_SIZE = 1024 * 1024              # bytes; a chunk is also finished at every flush
FLUSH_PERIOD_SEC = 0.5                # a chunk is on disk at most this long after its first write
ROSBAG2_RECORD = "rosbag2"
QUANSER_RECORD = "quanser_im"
RUN_RECORD = "quanser_im.run"
DEFINITION_DELIMITER = "=" * 80 + "\n"
INFINITE_DURATION_NS = 9_223_372_036_854_775_807     # RMW_DURATION_INFINITE


class BagError(Exception):
    """A bag that cannot be opened, written or salvaged; the message is one line."""


# --- message definitions, as rosbag2's LocalMessageDefinitionSource builds them -----------------

# A field type at the start of a .msg line ("std_msgs/Header" in "std_msgs/Header header",
# "MultiArrayDimension" in "MultiArrayDimension[] dim"), and an #include of an .idl file.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+", re.ASCII)
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)', re.ASCII)
_PRIMITIVE_TYPES = frozenset((
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string"))
_ROS_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$")
_MAX_DEPTH = 50


class DefinitionNotFound(LookupError):
    """No ``.msg`` / ``.idl`` file for a type under the package's share directory."""


def _definition_file(type_name, extension):
    """(package, text) of ``share/<pkg>/<ns>/<Type><extension>`` of ``pkg/Type`` or
    ``pkg/ns/Type`` (ns defaults to msg)."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    match = _TYPE_NAME.match(type_name)
    if not match:
        raise ValueError(f"not a ROS type name: {type_name!r}")
    package, namespace, name = match.group(1), match.group(2) or "msg", match.group(3)
    try:
        share = get_package_share_directory(package)
    except (PackageNotFoundError, ValueError):
        raise DefinitionNotFound(type_name) from None
    path = os.path.join(share, namespace, name + extension)
    try:
        with open(path, encoding="utf-8", newline="") as handle:
            return package, handle.read()
    except OSError:
        raise DefinitionNotFound(type_name) from None


def _dependencies(extension, text, package):
    """Sorted type names a definition refers to (rosbag2 keeps them in a std::set)."""
    if extension == ".idl":
        return sorted(set(_IDL_INCLUDE.findall(text)))
    found = set()
    for name in _MSG_FIELD_TYPE.findall(text):
        if name not in _PRIMITIVE_TYPES:
            found.add(name if "/" in name else f"{package}/{name}")
    return sorted(found)


def _full_text(root, extension, label):
    """The root definition followed, depth first, by each dependency not yet written,
    each after a delimiter (80 '=' and ``<label>: <type>``)."""
    seen = set()

    def append(type_name, depth):
        if depth <= 0:
            raise ValueError(f"definition of {root} nests too deep")
        package, text = _definition_file(type_name, extension)
        for dependency in _dependencies(extension, text, package):
            if dependency not in seen:
                seen.add(dependency)
                text += f"\n{DEFINITION_DELIMITER}{label}: {dependency}\n" \
                        + append(dependency, depth - 1)
        return text

    return append(root, _MAX_DEPTH)


@functools.lru_cache(maxsize=None)
def message_definition(type_name):
    """(schema encoding, complete definition text) of a message type, exactly as rosbag2
    Jazzy writes them into a bag: ``ros2msg`` from the ``.msg`` files, else ``ros2idl``
    from the ``.idl`` files, else ``("", "")`` when the type is not installed."""
    try:
        return SCHEMA_ENCODING, _full_text(type_name, ".msg", "MSG")
    except DefinitionNotFound:
        pass
    except ValueError:
        return "", ""
    try:
        return "ros2idl", (f"{DEFINITION_DELIMITER}IDL: {type_name}\n"
                           + _full_text(type_name, ".idl", "IDL"))
    except (DefinitionNotFound, ValueError):
        return "", ""


@functools.lru_cache(maxsize=None)
def type_hash(type_name):
    """The RIHS01 type hash of an installed type (from ``share/<pkg>/msg/<Type>.json``),
    ``""`` when it is not installed."""
    try:
        _, text = _definition_file(type_name, ".json")
        for entry in json.loads(text)["type_hashes"]:
            if entry["type_name"] == type_name:
                return entry["hash_string"]
    except (DefinitionNotFound, ValueError, KeyError, TypeError):
        pass
    return ""


@functools.lru_cache(maxsize=None)
def starts_with_header(type_name):
    """Whether the type's first field is a ``std_msgs/Header`` (its stamp is then the
    first 8 bytes after the CDR encapsulation, see :func:`header_stamp_ns`)."""
    try:
        package, text = _definition_file(type_name, ".msg")
    except (DefinitionNotFound, ValueError):
        return False
    for line in text.splitlines():
        words = line.split("#", 1)[0].split()
        if words:
            field_type = words[0] if "/" in words[0] else f"{package}/{words[0]}"
            return field_type == "std_msgs/Header" and len(words) == 2 and "=" not in line
    return False


_STAMP_LE, _STAMP_BE = struct.Struct("<iI"), struct.Struct(">iI")


def header_stamp_ns(data, default):
    """``header.stamp`` in nanoseconds of serialized CDR ``data`` of a type that
    :func:`starts_with_header`; ``default`` for a short message or a negative stamp."""
    if len(data) < 12:
        return default
    sec, nanosec = (_STAMP_LE if data[1] & 1 else _STAMP_BE).unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec if sec >= 0 else default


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


def _dump_yaml(value):
    return yaml.dump(value, Dumper=_RosbagYamlDumper, sort_keys=False,
                     default_flow_style=False, allow_unicode=True).rstrip("\n")


def qos_profiles_yaml(profiles):
    """The ``offered_qos_profiles`` channel metadata: the YAML list rosbag2 writes."""
    return _dump_yaml([dict(p) for p in profiles])


def parse_qos_profiles(text):
    """The list of profile dicts of an ``offered_qos_profiles`` value ([] if unreadable)."""
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return []
    return [p for p in profiles if isinstance(p, dict)] if isinstance(profiles, list) else []


# --- topic selection ----------------------------------------------------------------------

def parse_topic_list(value):
    """Absolute topic names from a ROS string array or a string ``"/a, /b"`` / ``"[/a, /b]"``."""
    if isinstance(value, str):
        value = value.strip()
        if value.startswith("[") and value.endswith("]"):
            value = value[1:-1]
        value = value.split(",")
    names = [str(name).strip().strip("'\"") for name in value]
    return ["/" + name.lstrip("/") for name in names if name]


def is_hidden(topic):
    """A topic with a name component starting with '_' (rosbag2 skips those unless asked)."""
    return any(part.startswith("_") for part in topic.split("/"))


class TopicFilter:
    """Which topics to take: the ``names`` listed, or those ``regex`` fully matches, or,
    with neither, every topic that is not hidden."""

    def __init__(self, names=(), regex=""):
        self.names = frozenset(names)
        try:
            self.regex = re.compile(regex) if regex else None
        except re.error as error:
            raise ValueError(f"invalid regular expression {regex!r}: {error}") from None
        self.everything = not self.names and self.regex is None

    def __call__(self, topic):
        if self.everything:
            return not is_hidden(topic)
        return topic in self.names or bool(self.regex and self.regex.fullmatch(topic))

    def __str__(self):
        if self.everything:
            return "all topics"
        parts = sorted(self.names) + ([f"regex {self.regex.pattern!r}"] if self.regex else [])
        return ", ".join(parts)


# --- writing ----------------------------------------------------------------------------------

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


class BagWriter:
    """A bag being written to ``path`` (never overwritten: the file must not exist).

    :meth:`add_topic` registers a topic of a ROS type (schema and channel as rosbag2
    writes them), :meth:`write` adds one serialized message, :meth:`close` writes the
    ``rosbag2`` metadata record and the summary. ``flush_period`` (s, per ``clock``):
    :meth:`write` and :meth:`flush_if_due` finish the open chunk and flush it to disk
    (with fsync when ``fsync``) once it is that old."""

    def __init__(self, path, compression="none", chunk_size=CHUNK_SIZE,
                 flush_period=FLUSH_PERIOD_SEC, fsync=True, clock=time.monotonic,
                 profile=PROFILE):
        if compression not in COMPRESSIONS:
            raise BagError(f"unknown compression {compression!r}; valid: "
                           f"{', '.join(COMPRESSIONS)}")
        self.path = os.fspath(path)
        self.compression = compression
        try:
            self._file = open(self.path, "xb")
        except FileExistsError:
            raise BagError(f"{self.path} exists; choose another path "
                           "(a bag is never overwritten)") from None
        except OSError as error:
            raise BagError(f"cannot create {self.path}: {error.strerror}") from None
        self._mcap = Writer(self._file, chunk_size=chunk_size,
                            compression=COMPRESSIONS[compression])
        self._mcap.start(profile=profile, library=LIBRARY)
        self._file.flush()                      # the file is an MCAP prefix from the start
        self._schemas = {}                      # (name, encoding, data) -> schema id
        self.topics: Dict[str, TopicRecord] = {}
        self._by_channel: Dict[int, TopicRecord] = {}
        self.message_count = 0
        self.start_time = self.end_time = None  # log times (ns) of the first / last message
        self._flush_period = flush_period
        self._fsync = fsync
        self._clock = clock
        self._chunk_started = None              # clock() of the first unflushed write
        self.closed = False

    # -- topics and metadata ---------------------------------------------------------------
    def add_topic(self, name, type_name, offered_qos_profiles=(), topic_type_hash=None):
        """Register a topic of a ROS message type; returns its channel id."""
        encoding, text = message_definition(type_name)
        return self.add_channel(
            name, type_name, encoding, text.encode(), MESSAGE_ENCODING,
            {"offered_qos_profiles": qos_profiles_yaml(offered_qos_profiles),
             "topic_type_hash": topic_type_hash or type_hash(type_name)})

    def add_channel(self, topic, schema_name, schema_encoding, schema_data, message_encoding,
                    metadata):
        """Register a channel with an explicit schema (e.g. one copied from another bag)."""
        if topic in self.topics:
            raise BagError(f"topic {topic} is already in {self.path}")
        key = (schema_name, schema_encoding, bytes(schema_data))
        if key not in self._schemas:
            self._schemas[key] = self._mcap.register_schema(*key)
        channel_id = self._mcap.register_channel(topic, message_encoding, self._schemas[key],
                                                 dict(metadata))
        record = TopicRecord(topic, schema_name, channel_id, message_encoding,
                             parse_qos_profiles(metadata.get("offered_qos_profiles", "")),
                             metadata.get("topic_type_hash", ""))
        self.topics[topic] = self._by_channel[channel_id] = record
        return channel_id

    def add_metadata(self, name, values):
        """A metadata record {str: str}; written to disk at once."""
        self._mcap.add_metadata(name, {str(k): str(v) for k, v in values.items()})
        self.flush()

    # -- messages ---------------------------------------------------------------------------
    def write(self, channel_id, data, log_time, publish_time=None):
        """One serialized message (``log_time``/``publish_time`` in ns since the epoch)."""
        record = self._by_channel[channel_id]
        record.message_count += 1
        self._mcap.add_message(channel_id, log_time, data,
                               log_time if publish_time is None else publish_time,
                               record.message_count & 0xFFFFFFFF)
        self.message_count += 1
        if self.start_time is None or log_time < self.start_time:
            self.start_time = log_time
        if self.end_time is None or log_time > self.end_time:
            self.end_time = log_time
        now = self._clock()
        if self._chunk_started is None:
            self._chunk_started = now
        elif now - self._chunk_started >= self._flush_period:
            self.flush()

    def flush_if_due(self):
        """Flush when the open chunk is ``flush_period`` old (call it from a timer)."""
        if self._chunk_started is not None \
                and self._clock() - self._chunk_started >= self._flush_period:
            self.flush()

    def flush(self):
        """Finish the open chunk and put everything written so far on disk."""
        self._mcap.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._chunk_started = None

    # -- the end ----------------------------------------------------------------------------
    def rosbag2_metadata(self):
        """rosbag2's BagMetadata (version 9) of what was written so far, as a dict."""
        start = self.start_time or 0
        duration = {"nanoseconds": (self.end_time or 0) - start}
        starting_time = {"nanoseconds_since_epoch": start}
        name = os.path.basename(self.path)
        return {
            "version": ROSBAG2_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": duration,
            "starting_time": starting_time,
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type,
                                    "serialization_format": t.message_encoding,
                                    "offered_qos_profiles": t.offered_qos_profiles,
                                    "type_description_hash": t.type_hash},
                 "message_count": t.message_count}
                for t in self.topics.values()],
            "compression_format": "",        # chunk compression is the storage's business
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [{"path": name, "starting_time": starting_time, "duration": duration,
                       "message_count": self.message_count}],
            "custom_data": None,
            "ros_distro": ROS_DISTRO,
        }

    def close(self):
        """Write the ``rosbag2`` metadata record, the summary and the footer."""
        if self.closed:
            return
        self.closed = True
        try:
            self._mcap.add_metadata(ROSBAG2_RECORD, {
                "serialized_metadata": _dump_yaml(self.rosbag2_metadata())})
            self._mcap.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def abandon(self):
        """Close the file without finishing the bag (it stays as a cut-off bag)."""
        self.closed = True
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- our metadata -----------------------------------------------------------------------------

def write_epoch_fields(writer, fields):
    """The metric field names of ``<agent>/metrics/epoch`` (``rl_agent.metrics.EPOCH_FIELDS``)."""
    writer.add_metadata(QUANSER_RECORD, {"epoch_fields": json.dumps(list(fields))})


def write_run_metadata(writer, source, content):
    """The run's description (e.g. its ``run.json``, any JSON-able value) and where it
    came from."""
    writer.add_metadata(RUN_RECORD, {"source": str(source),
                                     "content": json.dumps(content, sort_keys=True)})


def run_metadata(metadata):
    """(run description or None, epoch field names or None) from a bag's metadata
    records ({name: {key: value}}, e.g. :attr:`BagReader.metadata`)."""
    run = metadata.get(RUN_RECORD, {}).get("content")
    fields = metadata.get(QUANSER_RECORD, {}).get("epoch_fields")
    return (json.loads(run) if run else None,
            tuple(json.loads(fields)) if fields else None)


def load_metadata_file(path):
    """The content of a JSON or YAML file (a dict, list or scalar); BagError if unreadable."""
    try:
        with open(path, encoding="utf-8") as handle:
            text = handle.read()
    except OSError as error:
        raise BagError(f"cannot read metadata file {path}: {error.strerror}") from None
    try:
        return json.loads(text) if path.endswith(".json") else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as error:
        first = str(error).splitlines()[0]
        raise BagError(f"metadata file {path} is not valid JSON/YAML: {first}") from None


# --- reading ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class BagMessage:
    """One message of a bag: topic, times (ns since the epoch) and the serialized bytes."""

    topic: str
    log_time: int
    publish_time: int
    data: bytes


def _check_file(path):
    if not os.path.exists(path):
        raise BagError(f"{path}: no such file")
    if os.path.isdir(path):
        raise BagError(f"{path} is a directory, not an MCAP bag file")
    if os.path.getsize(path) == 0:
        raise BagError(f"{path} is empty (0 bytes)")


def _topic_record(channel, schema, count):
    return TopicRecord(channel.topic, schema.name if schema else "", channel.id,
                       channel.message_encoding,
                       parse_qos_profiles(channel.metadata.get("offered_qos_profiles", "")),
                       channel.metadata.get("topic_type_hash", ""), count)


class BagReader:
    """A complete bag (one with a summary), opened for reading.

    :attr:`topics` {name: :class:`TopicRecord`}, :attr:`message_count`,
    :attr:`start_time` / :attr:`end_time` (log times, ns), :attr:`metadata`
    {record name: {key: value}}; :meth:`messages` in log-time order. Every problem
    is a :class:`BagError` with a one-line message."""

    def __init__(self, path):
        self.path = os.fspath(path)
        _check_file(self.path)
        try:
            self._file = open(self.path, "rb")
        except OSError as error:
            raise BagError(f"cannot open {self.path}: {error.strerror}") from None
        try:
            self._open()
        except BaseException:
            self._file.close()
            raise

    def _open(self):
        if self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise BagError(f"{self.path} is not an MCAP file (its first bytes are not the "
                           "MCAP magic)")
        self._file.seek(-len(MCAP_MAGIC), os.SEEK_END)
        if self._file.tell() < len(MCAP_MAGIC) or self._file.read() != MCAP_MAGIC:
            raise BagError(f"{self.path} is cut off (its recorder was killed?); rewrite it "
                           f"with: ros2 run rl_agent recover {self.path} OUT.mcap")
        self._file.seek(0)
        try:
            self._reader = make_reader(self._file)
            self.header = self._reader.get_header()
            summary = self._reader.get_summary()
        except (McapError, ValueError, struct.error, EOFError) as error:
            raise BagError(f"{self.path} is damaged ({_first_line(error)})") from None
        if summary is None or summary.statistics is None:
            raise BagError(f"{self.path} has no summary; rewrite it with: "
                           f"ros2 run rl_agent recover {self.path} OUT.mcap")
        statistics = summary.statistics
        self._summary = summary
        self.message_count = statistics.message_count
        self.start_time = statistics.message_start_time
        self.end_time = statistics.message_end_time
        self.topics = {channel.topic: _topic_record(
            channel, summary.schemas.get(channel.schema_id),
            statistics.channel_message_counts.get(channel.id, 0))
            for channel in summary.channels.values()}
        try:
            self.metadata = {record.name: dict(record.metadata)
                             for record in self._reader.iter_metadata()}
        except (McapError, ValueError, struct.error) as error:
            raise BagError(f"{self.path}: unreadable metadata ({_first_line(error)})") from None

    def messages(self, topics=None) -> Iterator[BagMessage]:
        """The messages of ``topics`` (names; None for all) in log-time order."""
        try:
            for _, channel, message in self._reader.iter_messages(
                    topics=None if topics is None else list(topics), log_time_order=True):
                yield BagMessage(channel.topic, message.log_time, message.publish_time,
                                 message.data)
        except (McapError, ValueError, struct.error, EOFError) as error:
            raise BagError(f"{self.path} is damaged ({_first_line(error)})") from None

    def decoder(self, topic):
        """A function from a serialized message of ``topic`` to a Python object with its
        fields (mcap_ros2's dynamic decoder, built from the schema in the bag)."""
        from mcap_ros2.decoder import DecoderFactory
        channel = next(c for c in self._summary.channels.values() if c.topic == topic)
        schema = self._summary.schemas.get(channel.schema_id)
        decode = DecoderFactory().decoder_for(channel.message_encoding, schema)
        if decode is None:
            raise BagError(f"{self.path}: cannot decode {topic} ({channel.message_encoding}, "
                           f"schema {schema.encoding if schema else 'none'})")
        return decode

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


METRICS_TOPIC_SUFFIX = "/metrics/epoch"      # <agent>/metrics/epoch of the train node


def read_run_metrics(path):
    """(run description, epoch rows) of a bag recorded during a training run: the content
    of its ``quanser_im.run`` record (the run's run.json) and one {field: value} dict per
    message of its ``<agent>/metrics/epoch`` topic (Float64MultiArray; field names from
    the message's first dimension label, else the bag's ``epoch_fields``)."""
    with BagReader(path) as reader:
        description, fields = run_metadata(reader.metadata)
        if not isinstance(description, dict):
            raise BagError(f"{path} has no run description (record it with "
                           "-p metadata:=<run directory>/run.json)")
        topics = [t.name for t in reader.topics.values()
                  if t.name.endswith(METRICS_TOPIC_SUFFIX)
                  and t.type == "std_msgs/msg/Float64MultiArray"]
        if len(topics) > 1:
            raise BagError(f"{path} has several metrics topics ({', '.join(topics)})")
        rows = []
        if topics:
            decode = reader.decoder(topics[0])
            for message in reader.messages(topics):
                values = decode(message.data)
                label = values.layout.dim[0].label if values.layout.dim else ""
                names = label.split(",") if label else fields or ()
                rows.append(dict(zip(names, values.data)))
        return description, rows


def _first_line(error):
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


# --- salvaging --------------------------------------------------------------------------------

class RecordScan:
    """The records of an MCAP file in file order, up to its data end or up to the first
    record that is cut off or damaged (a bag whose writer was killed): header, schemas,
    channels, messages of every complete chunk, metadata. After iterating,
    :attr:`complete` says whether the data end was reached, :attr:`good_bytes` how many
    bytes were readable, :attr:`problem` what stopped the scan (None when complete),
    :attr:`compression` the compression of the first chunk ("none" if none)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        _check_file(self.path)
        self.complete = False
        self.good_bytes = 0
        self.problem = None
        self.compression = "none"
        self.size = os.path.getsize(self.path)

    def __iter__(self):
        first_chunk = True
        with open(self.path, "rb") as handle:
            records = StreamReader(handle, emit_chunks=True, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                    inner = [record]
                    if isinstance(record, Chunk):
                        inner = breakup_chunk(record, validate_crc=True)
                        if first_chunk:
                            self.compression = record.compression or "none"
                            first_chunk = False
                except StopIteration:
                    self.problem = "it ends before its summary"
                    return
                except Exception as error:  # noqa: BLE001 - any damage ends the salvage
                    self.problem = "it ends before its summary" \
                        if isinstance(error, EndOfFile) and handle.tell() == self.size \
                        else f"a record is cut off or damaged: {_first_line(error)}"
                    return
                if isinstance(record, (DataEnd, Footer)):
                    self.complete = True
                    self.good_bytes = self.size
                    return
                self.good_bytes = handle.tell()
                yield from inner


def flushed_messages(path):
    """The messages a (possibly still growing or cut-off) bag holds in complete chunks,
    in file order, as :class:`BagMessage` s."""
    channels = {}
    messages = []
    for record in RecordScan(path):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message) and record.channel_id in channels:
            messages.append(BagMessage(channels[record.channel_id], record.log_time,
                                       record.publish_time, record.data))
    return messages


@dataclass
class RecoveryReport:
    """What :func:`recover` found: messages and topics kept, whether the source was
    complete, how many of its bytes could be read, and why reading stopped."""

    messages: int
    topics: int
    complete: bool
    good_bytes: int
    size: int
    problem: Optional[str]

    def __str__(self):
        state = "complete" if self.complete else f"incomplete: {self.problem}"
        if not self.complete and self.good_bytes < self.size:
            state += f" (the {self.size - self.good_bytes} bytes from byte {self.good_bytes} on)"
        return f"{self.messages} messages on {self.topics} topics recovered; source {state}"


def recover(source, destination):
    """Rewrite the bag ``source`` (complete, or cut off by a kill or power loss) into a
    complete bag ``destination`` holding every message of its complete chunks, with its
    schemas, channels and metadata records (compression as the source's); the ``rosbag2``
    record is rebuilt from what was kept. Written beside ``destination``, then renamed."""
    source, destination = os.fspath(source), os.fspath(destination)
    if os.path.exists(destination):
        raise BagError(f"{destination} exists; choose another output path")
    scan = RecordScan(source)
    records = iter(scan)
    header = next(records, None)
    if not isinstance(header, Header):
        raise BagError(f"{source} is not an MCAP file ({scan.problem or 'no header'})")
    temporary = destination + ".partial"
    if os.path.exists(temporary):
        os.remove(temporary)
    writer = None
    schemas, channels, metadata = {}, {}, []
    try:
        for record in records:
            if isinstance(record, Metadata):
                if record.name != ROSBAG2_RECORD:
                    metadata.append(record)
                continue
            if writer is None:       # after the first chunk was read: its compression is known
                writer = BagWriter(temporary, scan.compression, profile=header.profile,
                                   flush_period=float("inf"), fsync=False)
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id) or Schema(0, "", "", b"")
                channels[record.id] = writer.add_channel(
                    record.topic, schema.name, schema.encoding, schema.data,
                    record.message_encoding, record.metadata)
            elif isinstance(record, Message) and record.channel_id in channels:
                writer.write(channels[record.channel_id], record.data, record.log_time,
                             record.publish_time)
        if writer is None:
            writer = BagWriter(temporary, scan.compression, profile=header.profile, fsync=False)
        for record in metadata:
            writer.add_metadata(record.name, record.metadata)
        writer.close()
        os.replace(temporary, destination)
    except BaseException:
        if writer is not None:
            writer.abandon()
        if os.path.exists(temporary):
            os.remove(temporary)
        raise
    return RecoveryReport(writer.message_count, len(writer.topics), scan.complete,
                          scan.good_bytes, scan.size, scan.problem)
