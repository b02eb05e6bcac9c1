"""Reading a complete bag (the format: ``rl_agent.recording.format``)."""
import contextlib
import io
import os
import struct
import zlib
from typing import Iterator

import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC

from rl_agent.recording.format import (BagError, BagMessage, TopicRecord, check_file,
                                       first_line, parse_qos_profiles)
from rl_agent.recording.salvage import RECORD_HEAD, RecordScan

FOOTER = struct.Struct("<QQI")       # summary start, summary offset start, summary CRC
CHUNK_HEAD = struct.Struct("<QQQII")  # message times, uncompressed size and CRC, name length
MAX_CHUNK_BYTES = 1 << 30    # what a chunk may claim to hold uncompressed (ours: ~1 MiB)
# what a damaged file makes the mcap library raise (a missing id in a damaged index:
# KeyError; a seek to a damaged offset: OSError; damaged compressed data: ZstdError, lz4's
# RuntimeError)
READ_ERRORS = (McapError, ValueError, struct.error, EOFError, KeyError, OSError,
               zstandard.ZstdError, RuntimeError)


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
        problem = self._summary_problem()
        if problem is not None:
            raise self._damaged(problem)
        self._file.seek(0)
        try:
            self._reader = make_reader(self._file, validate_crcs=True)
            self.header = self._reader.get_header()
            summary = self._reader.get_summary()
        except READ_ERRORS as error:
            raise self._damaged(first_line(error)) from None
        if summary is None or summary.statistics is None:
            raise BagError(f"{self.path} has no summary; rewrite it with: "
                           f"ros2 run rl_agent recover {self.path} OUT.mcap")
        problem = self._chunks_problem(summary.chunk_indexes)
        if problem is not None:
            raise self._damaged(problem)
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
        except READ_ERRORS as error:
            raise self._damaged(f"unreadable metadata: {first_line(error)}") from None

    def _damaged(self, problem):
        return BagError(f"{self.path} is damaged ({problem}); ros2 run rl_agent recover "
                        f"{self.path} OUT.mcap keeps the rest")

    def _chunks_problem(self, indexes):
        """What is wrong with a chunk's header as its index describes it (sizes the mcap
        library would allocate before checking anything), or None."""
        size = os.path.getsize(self.path)
        for index in indexes:
            where = f"the chunk at byte {index.chunk_start_offset}"
            if index.uncompressed_size > MAX_CHUNK_BYTES or \
                    index.chunk_start_offset + index.chunk_length > size:
                return f"{where} claims more bytes than there are"
            self._file.seek(index.chunk_start_offset)
            head = self._file.read(RECORD_HEAD.size + CHUNK_HEAD.size)
            if len(head) < RECORD_HEAD.size + CHUNK_HEAD.size:
                return f"{where} is cut off"
            opcode, length = RECORD_HEAD.unpack_from(head)
            _, _, uncompressed, _, name_length = CHUNK_HEAD.unpack_from(head, RECORD_HEAD.size)
            name = self._file.read(min(name_length, 64)).decode("ascii", "replace")
            records = struct.unpack("<Q", self._file.read(8).ljust(8, b"\xff"))[0]
            if (opcode, RECORD_HEAD.size + length, uncompressed, name, records) != (
                    Opcode.CHUNK, index.chunk_length, index.uncompressed_size,
                    index.compression, index.compressed_size):
                return f"{where} does not match its index"
        return None

    def _summary_problem(self):
        """What is wrong with the footer or the summary (checked against the footer's
        CRC when it has one), or None."""
        size = self._file.seek(0, os.SEEK_END)
        footer_at = size - len(MCAP_MAGIC) - RECORD_HEAD.size - FOOTER.size
        if footer_at < len(MCAP_MAGIC):
            return "too short for a footer"
        self._file.seek(footer_at)
        opcode, length = RECORD_HEAD.unpack(self._file.read(RECORD_HEAD.size))
        start, _, crc = FOOTER.unpack(self._file.read(FOOTER.size))
        if (opcode, length) != (0x02, FOOTER.size):
            return "its footer is not an MCAP footer"
        if crc == 0 or start == 0:
            return None
        if not len(MCAP_MAGIC) <= start <= footer_at:
            return "its footer points outside the file"
        self._file.seek(start)
        computed, left = 0, footer_at + RECORD_HEAD.size + FOOTER.size - 4 - start
        while left:
            piece = self._file.read(min(left, 1 << 20))
            computed, left = zlib.crc32(piece, computed), left - len(piece)
        return None if computed == crc else "its summary fails its CRC check"

    def messages(self, topics=None) -> Iterator[BagMessage]:
        """The messages of ``topics`` (names; None for all) in log-time order."""
        try:
            for _, channel, message in self._reader.iter_messages(
                    topics=None if topics is None else list(topics), log_time_order=True):
                yield BagMessage(channel.topic, message.log_time, message.publish_time,
                                 message.data)
        except READ_ERRORS as error:
            raise self._damaged(first_line(error)) from None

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
        try:     # the parser prints what it cannot parse besides raising it
            with contextlib.redirect_stderr(io.StringIO()):
                decode = DecoderFactory().decoder_for(channel.message_encoding, schema)
        except Exception as error:  # noqa: BLE001 - the bag's schema text: any parse failure
            raise BagError(f"{self.path}: cannot decode {topic}: its schema is damaged or "
                           f"not a ROS 2 message definition ({first_line(error)})") from None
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
