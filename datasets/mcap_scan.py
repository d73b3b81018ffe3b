"""A forward scanner of MCAP files that recovers unfinished recordings.

rosbags reads an MCAP file from its summary section at the end, so a file
whose writer was killed (no summary, no footer) cannot be opened by it. This
scanner follows the MCAP record stream from the start instead (the format
is specified at https://mcap.dev/spec): it reads the header, then every
record in turn, decompressing chunks, and yields schemas, channels and
messages as it meets them. Where the file ends inside a record it stops and
reports the offset of that record, so a reader can use everything before it;
a record that is inconsistent although complete (bad chunk, checksum
mismatch, inner record overrunning its chunk) is corruption and raises.
"""

from __future__ import annotations

import dataclasses
import pathlib
import struct
import zlib
from collections.abc import Iterator
from typing import BinaryIO

from datasets.errors import DatasetError

__all__ = ["MAGIC", "Schema", "Channel", "Message", "Truncation", "McapScanner"]

MAGIC = b"\x89MCAP0\r\n"

_OP_NAMES = {
    0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
    0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
    0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
    0x0E: "summary offset", 0x0F: "data end",
}


@dataclasses.dataclass(frozen=True)
class Schema:
    """An MCAP schema record: a message type and its definition text."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclasses.dataclass(frozen=True)
class Channel:
    """An MCAP channel record: a topic with its schema and encoding."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str


@dataclasses.dataclass(frozen=True)
class Message:
    """One message: its channel, log time (ns), byte offset of its record and payload."""

    channel_id: int
    log_time_ns: int
    offset: int
    data: bytes


@dataclasses.dataclass(frozen=True)
class Truncation:
    """Where an unfinished file ends: the offset of the incomplete record and why."""

    offset: int
    reason: str


class _Buf:
    """Bounds-checked little-endian reads from a bytes object."""

    def __init__(self, data: bytes, where: str) -> None:
        self.data = data
        self.pos = 0
        self.where = where

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise DatasetError(f"{self.where}: field of {n} bytes overruns the record "
                               f"({len(self.data) - self.pos} left)")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return int(struct.unpack("<H", self.take(2))[0])

    def u32(self) -> int:
        return int(struct.unpack("<I", self.take(4))[0])

    def u64(self) -> int:
        return int(struct.unpack("<Q", self.take(8))[0])

    def string(self) -> str:
        raw = self.take(self.u32())
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DatasetError(f"{self.where}: string is not UTF-8: {exc}") from None

    def rest(self) -> bytes:
        out = self.data[self.pos:]
        self.pos = len(self.data)
        return out


def _decompress(data: bytes, compression: str, size: int, where: str) -> bytes:
    try:
        if compression == "":
            raw = data
        elif compression == "zstd":
            from backports import zstd

            raw = zstd.decompress(data)
        elif compression == "lz4":
            import lz4.frame

            raw = lz4.frame.decompress(data)
        else:
            raise DatasetError(f"{where}: unsupported chunk compression {compression!r}")
    except DatasetError:
        raise
    except Exception as exc:  # decompressors raise their own error types
        raise DatasetError(f"{where}: chunk does not decompress ({compression}): {exc}") from None
    if len(raw) != size:
        raise DatasetError(f"{where}: chunk holds {len(raw)} bytes, its header says {size}")
    return raw


class McapScanner:
    """Scan an MCAP file record by record.

    Parameters
    ----------
    path : path-like
        The ``.mcap`` file.

    Attributes
    ----------
    schemas, channels : dict
        Filled while scanning (by id).
    truncation : Truncation or None
        Set when the scan ended inside an incomplete record (or the file has
        no data-end record): the writer did not finish the file.
    complete : bool
        True when the file ended with its footer and closing magic.
    data_complete : bool
        True once the data section's end record was read (every message is
        there even if the summary after it is cut).
    """

    def __init__(self, path: str | pathlib.Path) -> None:
        self.path = pathlib.Path(path)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.truncation: Truncation | None = None
        self.complete = False
        self.data_complete = False
        self.profile = ""

    def _where(self, offset: int, what: str = "") -> str:
        return f"{self.path}: at byte {offset}{' (' + what + ')' if what else ''}"

    def messages(self) -> Iterator[Message]:
        """Yield every message in file order, filling schemas and channels on the way.

        Raises
        ------
        DatasetError
            On a bad magic, a bad header or a corrupt record. An incomplete
            last record does not raise: the scan stops and ``truncation`` says where.
        """
        self.schemas.clear()
        self.channels.clear()
        self.truncation = None
        self.complete = False
        self.data_complete = False
        try:
            size = self.path.stat().st_size
            f = self.path.open("rb")
        except OSError as exc:
            raise DatasetError(f"{self.path}: cannot open: {exc.strerror}") from None
        with f:
            yield from self._scan(f, size)

    def _scan(self, f: BinaryIO, size: int) -> Iterator[Message]:
        magic = f.read(8)
        if len(magic) < 8:
            if MAGIC.startswith(magic):
                self.truncation = Truncation(0, f"file ends after {len(magic)} bytes, "
                                                "inside the MCAP magic")
                return
        if magic != MAGIC:
            raise DatasetError(f"{self._where(0)}: not an MCAP file (bad magic {magic!r})")
        offset = 8
        first = True
        in_summary = False
        while True:
            head = f.read(9)
            if len(head) == 0:
                what = "the footer" if in_summary else "the data-end record"
                self.truncation = Truncation(offset, f"file ends before {what}")
                return
            if len(head) < 9:
                self.truncation = Truncation(offset, f"file ends inside a record header "
                                                     f"({len(head)} of 9 bytes)")
                return
            op, length = head[0], int(struct.unpack("<Q", head[1:])[0])
            name = _OP_NAMES.get(op, f"opcode 0x{op:02x}")
            if offset + 9 + length > size:
                self.truncation = Truncation(
                    offset, f"{name} record of {length} bytes runs past the end of the file "
                            f"({size} bytes)")
                return
            if first and op != 0x01:
                raise DatasetError(f"{self._where(offset)}: first record is {name}, not header")
            first = False
            body = f.read(length)
            where = self._where(offset, name)
            if op == 0x02:
                tail = f.read(8)
                if tail != MAGIC:
                    if len(tail) < 8 and MAGIC.startswith(tail):
                        self.truncation = Truncation(offset + 9 + length,
                                                     "file ends inside the closing magic")
                        return
                    raise DatasetError(f"{where}: footer not followed by the MCAP magic")
                self.complete = True
                return
            if op == 0x0F:
                # Data section complete; the summary is only an index, skip its records.
                in_summary = True
                self.data_complete = True
            if in_summary:
                offset += 9 + length
                continue
            if op == 0x01:
                b = _Buf(body, where)
                self.profile = b.string()
            elif op == 0x06:
                yield from self._chunk(body, offset, where)
            else:
                msg = self._record(op, body, offset, where)
                if msg is not None:
                    yield msg
            offset += 9 + length

    def _record(self, op: int, body: bytes, offset: int, where: str) -> Message | None:
        b = _Buf(body, where)
        if op == 0x03:
            sid = b.u16()
            name, enc = b.string(), b.string()
            self.schemas[sid] = Schema(sid, name, enc, b.take(b.u32()))
        elif op == 0x04:
            cid, sid = b.u16(), b.u16()
            topic, enc = b.string(), b.string()
            b.take(b.u32())  # metadata map
            if sid and sid not in self.schemas:
                raise DatasetError(f"{where}: channel {topic!r} names unknown schema {sid}")
            self.channels[cid] = Channel(cid, sid, topic, enc)
        elif op == 0x05:
            cid = b.u16()
            b.u32()  # sequence
            log_time = b.u64()
            b.u64()  # publish time
            if cid not in self.channels:
                raise DatasetError(f"{where}: message on unknown channel {cid}")
            return Message(cid, log_time, offset, b.rest())
        return None

    def _chunk(self, body: bytes, offset: int, where: str) -> Iterator[Message]:
        b = _Buf(body, where)
        b.u64()
        b.u64()  # message start and end time
        usize, crc = b.u64(), b.u32()
        compression = b.string()
        raw = _decompress(b.take(b.u64()), compression, usize, where)
        if crc and (zlib.crc32(raw) & 0xFFFFFFFF) != crc:
            raise DatasetError(f"{where}: chunk checksum mismatch")
        inner = 0
        out = []
        while inner < len(raw):
            if inner + 9 > len(raw):
                raise DatasetError(f"{where}: chunk ends inside a record header at "
                                   f"chunk byte {inner}")
            op, length = raw[inner], int(struct.unpack("<Q", raw[inner + 1:inner + 9])[0])
            if inner + 9 + length > len(raw):
                raise DatasetError(f"{where}: record at chunk byte {inner} of {length} bytes "
                                   f"overruns the chunk")
            name = _OP_NAMES.get(op, f"opcode 0x{op:02x}")
            msg = self._record(op, raw[inner + 9:inner + 9 + length], offset,
                               f"{where}, {name} at chunk byte {inner}")
            if msg is not None:
                out.append(msg)
            inner += 9 + length
        # Messages are yielded only once the whole chunk proved consistent.
        yield from out
