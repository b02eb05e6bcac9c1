"""Writing a bag (the format: ``rl_agent.recording.format``).

A writer finishes a chunk and flushes (and fsyncs) it at least every
:data:`FLUSH_PERIOD_SEC` (:meth:`BagWriter.flush_if_due`), so a writer killed at any
moment leaves a file whose complete chunks hold everything up to the last flush;
``rl_agent.recording.salvage`` reads and completes such a file.
"""
import os
import time
from typing import Dict

from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from rl_agent.recording.definitions import message_definition, type_hash
from rl_agent.recording.format import (MESSAGE_ENCODING, PROFILE, ROS_DISTRO,
                                       ROSBAG2_METADATA_VERSION, ROSBAG2_RECORD, BagError,
                                       TopicRecord, dump_yaml, parse_qos_profiles,
                                       qos_profiles_yaml)

LIBRARY = "quanser_im rl_agent.recording"
COMPRESSIONS = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD}
CHUNK_SIZE = 1024 * 1024              # bytes; a chunk is also finished at every flush
# A chunk is on disk at most this long after its first write. Each chunk costs the writer
# about 0.9 kB of index (7 topics) kept for the summary until close: at 0.5 s a recorder
# grew 8.9 % in an hour (benchmarks/long_run.py), 6.2 MB; at 2 s, 1.6 MB
# (benchmarks/bag_index_memory.py).
FLUSH_PERIOD_SEC = 2.0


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
        # enable_data_crcs stays off (the default): add_channel writes records into the
        # file beside the Writer, which a data-section CRC would not count
        self._mcap = Writer(self._file, chunk_size=chunk_size,
                            compression=COMPRESSIONS[compression], enable_data_crcs=False)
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
        """Register a channel with an explicit schema (e.g. one copied from another bag).

        The schema and channel records are also written outside any chunk, at once (MCAP
        allows identical repeats): a damaged chunk never takes a topic's definition with
        it, so ``salvage`` reads the later chunks' messages."""
        if topic in self.topics:
            raise BagError(f"topic {topic} is already in {self.path}")
        self.flush()                  # the chunk so far ends before the definitions
        definitions = RecordBuilder()
        key = (schema_name, schema_encoding, bytes(schema_data))
        if key not in self._schemas:
            self._schemas[key] = self._mcap.register_schema(*key)
            Schema(id=self._schemas[key], name=schema_name, encoding=schema_encoding,
                   data=key[2]).write(definitions)
        channel_id = self._mcap.register_channel(topic, message_encoding, self._schemas[key],
                                                 dict(metadata))
        Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                metadata=dict(metadata), schema_id=self._schemas[key]).write(definitions)
        self._file.write(definitions.end())
        self._file.flush()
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
                "serialized_metadata": dump_yaml(self.rosbag2_metadata())})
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
