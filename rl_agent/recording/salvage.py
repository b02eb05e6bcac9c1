"""Salvaging a bag cut off by a kill or a power loss, or damaged on disk (what ``mcap
recover`` does): :class:`RecordScan` reads it as it is, skipping damaged records and
resynchronising on the next readable one; :func:`recover` rewrites it into a complete
bag and says what was lost."""
import io
import mmap
import os
import re
import struct
from dataclasses import dataclass, field
from typing import List, Optional

from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex,
                          Metadata, Schema)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC

from rl_agent.recording.format import ROSBAG2_RECORD, BagError, BagMessage, check_file, first_line
from rl_agent.recording.writer import BagWriter


RECORD_HEAD = struct.Struct("<BQ")           # opcode, length of every MCAP record
CHUNK_TIMES = struct.Struct("<QQ")           # a chunk's first two fields: message start, end
RESYNC_OPCODES = re.compile(rb"[\x06\x0c\x0f]")   # chunk, metadata, data end: where to resume


@dataclass(frozen=True)
class LostSpan:
    """Bytes of a bag that could not be read: where, why, and what they held when their
    chunk's header and message indexes say so (``messages`` None: unknown)."""

    start: int
    end: int
    reason: str
    messages: Optional[int] = None
    first_time: Optional[int] = None
    last_time: Optional[int] = None

    def __str__(self):
        what = f"{self.messages} messages" if self.messages is not None else "messages"
        when = "" if self.first_time is None else \
            f" logged {self.first_time * 1e-9:.3f}–{self.last_time * 1e-9:.3f} s"
        return f"{what}{when} (bytes {self.start}–{self.end}: {self.reason})"


def _record_at(data, pos):
    """(record or None for an unknown type, end) of the record at ``pos``; None when it
    runs past the end of the file (cut off); raises on a damaged record, chunks included
    (their CRC is checked)."""
    if pos + RECORD_HEAD.size > len(data):
        return None
    opcode, length = RECORD_HEAD.unpack_from(data, pos)
    end = pos + RECORD_HEAD.size + length
    if end > len(data):
        return None
    if opcode not in tuple(Opcode):
        return None, end
    stream = StreamReader(io.BytesIO(data[pos:end]), skip_magic=True, emit_chunks=True,
                          validate_crcs=True)
    record = next(stream.records)
    if isinstance(record, Chunk):
        breakup_chunk(record, validate_crc=True)
    return record, end


def _resync(data, start):
    """The offset of the first readable chunk, metadata or data-end record after
    ``start``, or None."""
    for match in RESYNC_OPCODES.finditer(data, start):
        try:
            found = _record_at(data, match.start())
        except Exception:  # noqa: BLE001 - not a record boundary: keep looking
            continue
        if found is not None and isinstance(found[0], (Chunk, Metadata, DataEnd)):
            return match.start()
    return None


def _lost(data, pos, why):
    """The LostSpan of a damaged record at ``pos`` and where reading may resume (after
    its message indexes when they are readable, else the next readable record)."""
    opcode, length = RECORD_HEAD.unpack_from(data, pos)
    end = pos + RECORD_HEAD.size + length
    first = last = messages = None
    if opcode == Opcode.CHUNK and pos + RECORD_HEAD.size + CHUNK_TIMES.size <= len(data):
        first, last = CHUNK_TIMES.unpack_from(data, pos + RECORD_HEAD.size)
    resume = None
    if opcode == Opcode.CHUNK and end <= len(data):
        # the message indexes after a chunk say how many messages it held
        count, at = 0, end
        while True:
            try:
                found = _record_at(data, at)
            except Exception:  # noqa: BLE001 - the indexes end here
                break
            if found is None or not isinstance(found[0], MessageIndex):
                break
            count += len(found[0].records)
            at = found[1]
        if at > end:
            messages, resume = count, at
    if resume is None:
        resume = _resync(data, pos + 1)
    if first is not None and not first <= last:
        first = last = None
    kind = Opcode(opcode).name.lower() if opcode in tuple(Opcode) else "record"
    reason = f"a {kind} is damaged: {why}"
    span = LostSpan(pos, resume if resume is not None else len(data), reason, messages,
                    first, last)
    return span, resume


class RecordScan:
    """The records of an MCAP file in file order: header, schemas, channels, messages of
    every readable chunk, metadata, up to its data end or the point where the file is cut
    off (a bag whose writer was killed). A damaged chunk or record is skipped: reading
    resumes at the next readable one, and :attr:`lost` lists what was skipped. After
    iterating, :attr:`complete` says whether the data end was reached,
    :attr:`good_bytes` how many bytes were readable before the cut, :attr:`problem` what
    ended the scan (None when complete), :attr:`compression` the compression of the first
    chunk ("none" if none). A message whose channel is defined nowhere before it (the
    definition was in a damaged chunk of a bag written before ``BagWriter`` also wrote
    definitions outside chunks) is not yielded; :attr:`lost` ends with a span that counts
    such messages."""

    def __init__(self, path):
        self.path = os.fspath(path)
        check_file(self.path)
        self.complete = False
        self.good_bytes = 0
        self.problem = None
        self.compression = "none"
        self.lost = []
        self.size = os.path.getsize(self.path)

    def __iter__(self):
        orphans = []          # (bytes start, end of the record or chunk, log time) each
        channels = set()
        for record, start, end in self._records():
            if isinstance(record, Channel):
                channels.add(record.id)
            elif isinstance(record, Message) and record.channel_id not in channels:
                orphans.append((start, end, record.log_time))
                continue
            yield record
        if orphans:
            times = [time for _, _, time in orphans]
            self.lost.append(LostSpan(orphans[0][0], orphans[-1][1],
                                      "their channel's definition was lost",
                                      len(orphans), min(times), max(times)))

    def _records(self):
        """(record, start, end): each record in file order with the bytes of it (of its
        chunk, for a chunk's records)."""
        with open(self.path, "rb") as handle, \
                mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
            if data[:len(MCAP_MAGIC)] != MCAP_MAGIC:
                self.problem = "it does not start with the MCAP magic"
                return
            pos = self.good_bytes = len(MCAP_MAGIC)
            first_chunk = True
            while True:
                try:
                    found = _record_at(data, pos)
                    why = None if found is not None or _resync(data, pos + 1) is None \
                        else "its length runs past the end of the file"
                except Exception as error:  # noqa: BLE001 - any damage: skip to the next
                    why = first_line(error)
                if why is not None:
                    span, resume = _lost(data, pos, why)
                    self.lost.append(span)
                    if resume is None:
                        self.problem = f"nothing readable after byte {pos}"
                        return
                    pos = resume
                    continue
                if found is None:               # the writer was killed while writing it
                    self.problem = "it ends before its summary"
                    return
                record, start, pos = found[0], pos, found[1]
                if isinstance(record, (DataEnd, Footer)):
                    self.complete = True
                    self.good_bytes = self.size
                    return
                self.good_bytes = pos
                if isinstance(record, Chunk):
                    if first_chunk:
                        self.compression = record.compression or "none"
                        first_chunk = False
                    for inner in breakup_chunk(record, validate_crc=True):
                        yield inner, start, pos
                elif record is not None:
                    yield record, start, pos


def flushed_messages(path):
    """The messages a (possibly still growing or cut-off) bag holds in complete chunks,
    in file order, as :class:`BagMessage` s."""
    channels = {}
    messages = []
    for record in RecordScan(path):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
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
    lost: List[LostSpan] = field(default_factory=list)

    def __str__(self):
        state = "complete" if self.complete else f"incomplete: {self.problem}"
        if not self.complete and self.good_bytes < self.size:
            state += f" (the {self.size - self.good_bytes} bytes from byte {self.good_bytes} on)"
        lost = "".join(f"; lost {span}" for span in self.lost)
        return f"{self.messages} messages on {self.topics} topics recovered; source {state}{lost}"


def _copy_channel(writer, channel, schemas):
    """Register ``channel`` (a source bag's record, its schema among ``schemas``) with
    ``writer``; its new channel id."""
    schema = schemas.get(channel.schema_id) or Schema(id=0, name="", encoding="", data=b"")
    return writer.add_channel(channel.topic, schema.name, schema.encoding, schema.data,
                              channel.message_encoding, channel.metadata)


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
    schemas, definitions, channels, metadata = {}, {}, {}, []
    try:
        for record in records:
            if isinstance(record, Metadata):
                if record.name != ROSBAG2_RECORD:
                    metadata.append(record)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                definitions.setdefault(record.id, record)        # MCAP repeats them
            elif isinstance(record, Message):
                if writer is None:   # a chunk was read: the source's compression is known
                    writer = BagWriter(temporary, scan.compression, profile=header.profile,
                                       flush_period=float("inf"), fsync=False)
                if record.channel_id not in channels:
                    channels[record.channel_id] = _copy_channel(
                        writer, definitions[record.channel_id], schemas)
                writer.write(channels[record.channel_id], record.data, record.log_time,
                             record.publish_time)
        if writer is None:
            writer = BagWriter(temporary, scan.compression, profile=header.profile, fsync=False)
        for channel_id, definition in definitions.items():
            if channel_id not in channels:                      # a topic without messages
                channels[channel_id] = _copy_channel(writer, definition, schemas)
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
                          scan.good_bytes, scan.size, scan.problem, scan.lost)
