"""Reading a complete bag (the format: ``rl_agent.recording.format``)."""
import os
import struct
from typing import Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC

from rl_agent.recording.format import (BagError, BagMessage, TopicRecord, check_file,
                                       first_line, parse_qos_profiles)
from rl_agent.recording.salvage import RecordScan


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
        check_file(self.path)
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
            self._reader = make_reader(self._file, validate_crcs=True)
            self.header = self._reader.get_header()
            summary = self._reader.get_summary()
        except (McapError, ValueError, struct.error, EOFError) as error:
            raise BagError(f"{self.path} is damaged ({first_line(error)})") from None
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
            raise BagError(f"{self.path}: unreadable metadata ({first_line(error)})") from None

    def messages(self, topics=None) -> Iterator[BagMessage]:
        """The messages of ``topics`` (names; None for all) in log-time order."""
        try:
            for _, channel, message in self._reader.iter_messages(
                    topics=None if topics is None else list(topics), log_time_order=True):
                yield BagMessage(channel.topic, message.log_time, message.publish_time,
                                 message.data)
        except (McapError, ValueError, struct.error, EOFError) as error:
            raise BagError(f"{self.path} is damaged ({first_line(error)})") from None

    def damage(self):
        """What of the bag cannot be read (``salvage.LostSpan`` s, [] for a sound bag):
        a full read that checks every chunk."""
        scan = RecordScan(self.path)
        for _ in scan:
            pass
        return scan.lost

    def require_sound(self):
        """BagError saying what is damaged and how to keep the rest, unless the bag is
        sound."""
        lost = self.damage()
        if lost:
            raise BagError(f"{self.path} is damaged: {lost[0]}"
                           + (f" and {len(lost) - 1} more place(s)" if len(lost) > 1 else "")
                           + f"; ros2 run rl_agent recover {self.path} OUT.mcap keeps the rest")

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
