"""The one tolerant MCAP reader of the project (ROS-free): every message of a file, also of one cut short.

A recorder killed (``kill -9``) or stopped by a write failure leaves an MCAP file without summary
and footer, possibly with a partial last record. :func:`scan_mcap_records` reads the file as a
stream of top-level records up to the first incomplete or corrupt one: records are read whole
(opcode, length, body) before they are parsed, so a partial record is never parsed, and a chunk
is CRC-checked and decompressed whole before any of its records is yielded (all or nothing).
:class:`McapScan` says where and why reading stopped. Why not the ``mcap`` package's
``StreamReader``: a cut inside a record body (e.g. in the MessageIndex records after every chunk)
makes it raise ``struct.error``, which it does not catch, and it cannot say where the cut is.

Used by the bag writer's recovery (:func:`lepex_ros.bag.writer.recover_bag`) and by the run
loader (:func:`lepex_ros.analysis.bagdata.scan_mcap`).
"""
from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

__all__ = ["MCAP_MAGIC", "McapScan", "McapRecordScan", "scan_mcap_records", "read_mcap_messages_tolerant"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class McapScan:
    """Where :func:`scan_mcap_records` stopped in one MCAP file."""

    path: Path
    size: int = 0
    good_offset: int = 0          # end of the last complete, valid record [bytes]
    complete: bool = False        # DataEnd (or the footer) was reached: every message was read
    footer: bool = False          # the footer was reached (``to_footer``): the summary is intact too
    n_messages: int = 0           # messages read (all topics)
    n_chunks: int = 0
    n_orphans: int = 0            # messages of an undeclared channel (skipped by read_mcap_messages_tolerant)
    reason: str = ""              # why reading stopped before the end asked for
    types: dict[str, str] = field(default_factory=dict)   # topic -> schema name

    @property
    def data_complete(self) -> bool:
        """Every message was read (the data section's DataEnd was reached)."""
        return self.complete

    def describe(self) -> str:
        return (f"{self.path.name}: {self.reason}; read {self.n_messages} message(s) from the first "
                f"{self.good_offset} of {self.size} bytes (the last complete record ends at byte "
                f"{self.good_offset}); anything after that offset is lost")


McapRecordScan = McapScan      # the writer's former name


def _opcode_name(opcode: int) -> str:
    from mcap.opcode import Opcode
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"


def scan_mcap_records(path: str | os.PathLike, scan: McapScan | None = None, to_footer: bool = False) -> Iterator:
    """The Schema, Channel and Message records of an MCAP file's data section, in file order, up to
    the first incomplete or corrupt record (module docstring). Pass ``scan`` to learn where and why
    reading stopped. ``to_footer``: after DataEnd, read on through the summary to the footer
    (``scan.footer``), yielding nothing more. A file without the MCAP magic yields nothing (``reason``
    says so)."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import breakup_chunk

    path = Path(path)
    scan = scan if scan is not None else McapScan(path)
    scan.path = path
    parsers = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel}
    with open(path, "rb") as fh:
        scan.size = os.fstat(fh.fileno()).st_size
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            scan.reason = "not an MCAP file (bad or missing magic)"
            return
        pos = scan.good_offset = len(MCAP_MAGIC)
        while True:
            head = fh.read(9)
            if len(head) < 9:
                scan.reason = (f"the file ends without {'an MCAP footer' if scan.complete else 'DataEnd/footer'} "
                               "(cut on a record boundary)" if not head else
                               f"cut inside the header of the record at byte {pos}")
                break
            opcode, length = head[0], int.from_bytes(head[1:], "little")
            left = scan.size - pos - 9
            if length > left:
                scan.reason = (f"cut inside a {_opcode_name(opcode)} record at byte {pos} ({length} bytes long, "
                               f"only {left} in the file)")
                break
            body = fh.read(length)
            if opcode == Opcode.FOOTER:
                scan.complete = scan.footer = True
                scan.good_offset = pos + 9 + length
                return
            if opcode == Opcode.DATA_END:
                scan.complete = True
                scan.good_offset = pos + 9 + length
                if not to_footer:
                    return
                pos += 9 + length
                continue
            records = []
            if not scan.complete:       # the summary after DataEnd repeats schemas and channels: not yielded
                try:
                    if opcode == Opcode.CHUNK:
                        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                        records = list(breakup_chunk(chunk, validate_crc=True))     # all or nothing
                        scan.n_chunks += 1
                    elif opcode == Opcode.MESSAGE:
                        records = [Message.read(ReadDataStream(io.BytesIO(body)), length)]
                    elif opcode in parsers:
                        records = [parsers[opcode].read(ReadDataStream(io.BytesIO(body)))]
                except Exception as exc:   # noqa: BLE001 - a corrupt record: stop, keep what was read
                    scan.reason = (f"corrupt {_opcode_name(opcode)} record at byte {pos}: "
                                   f"{type(exc).__name__}: {exc}")
                    break
            pos += 9 + length
            scan.good_offset = pos
            for record in records:
                if isinstance(record, (Schema, Channel, Message)):
                    scan.n_messages += isinstance(record, Message)
                    yield record
    if scan.complete and scan.reason:
        scan.reason += " (in the summary section, after DataEnd: every message was read)"


def read_mcap_messages_tolerant(path: str | os.PathLike, scan: McapScan | None = None,
                                to_footer: bool = False) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) for every message in the data section of an MCAP file, also one
    cut short (:func:`scan_mcap_records`); ``scan.types`` gets each topic's schema name, messages
    of an undeclared channel are skipped and counted (``scan.n_orphans``)."""
    from mcap.records import Channel, Message, Schema

    scan = scan if scan is not None else McapScan(Path(path))
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    for record in scan_mcap_records(path, scan, to_footer):
        if isinstance(record, Message):
            topic = channels.get(record.channel_id)
            if topic is None:
                scan.n_orphans += 1
                continue
            yield topic, record.log_time, bytes(record.data)
        elif isinstance(record, Channel):
            channels[record.id] = record.topic
            scan.types.setdefault(record.topic, schemas.get(record.schema_id, ""))
        elif isinstance(record, Schema):
            schemas[record.id] = record.name
