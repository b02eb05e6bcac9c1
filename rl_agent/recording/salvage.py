"""Salvaging a bag cut off by a kill or a power loss (what ``mcap recover`` does):
:class:`RecordScan` reads it as it is, :func:`recover` rewrites it into a complete bag."""
import os
from dataclasses import dataclass
from typing import Optional

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from rl_agent.recording.format import ROSBAG2_RECORD, BagError, BagMessage, check_file, first_line
from rl_agent.recording.writer import BagWriter


class RecordScan:
    """The records of an MCAP file in file order, up to its data end or up to the first
    record that is cut off or damaged (a bag whose writer was killed): header, schemas,
    channels, messages of every complete chunk, metadata. After iterating,
    :attr:`complete` says whether the data end was reached, :attr:`good_bytes` how many
    bytes were readable, :attr:`problem` what stopped the scan (None when complete),
    :attr:`compression` the compression of the first chunk ("none" if none)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        check_file(self.path)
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
                        else f"a record is cut off or damaged: {first_line(error)}"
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
