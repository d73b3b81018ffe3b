"""A forward scanner of ROS 1 bags (format 2.0) that recovers unfinished bags.

rosbags (like ``rosbag`` itself) reads a ROS 1 bag through the index at its
end, so a bag whose recorder was killed (``index_pos`` 0, the
``.bag.active`` files ``rosbag record`` leaves behind) or a truncated bag
cannot be opened without ``rosbag reindex``. This scanner reads the record
stream from the start instead (format: http://wiki.ros.org/Bags/Format/2.0):
bag header, then chunks (none / bz2 / lz4) holding connection and message
records, then the index. It stops at the first incomplete record and says
where; an inconsistent complete record is corruption and raises.
"""

from __future__ import annotations

import bz2
import dataclasses
import pathlib
import struct
from collections.abc import Iterator
from typing import BinaryIO

from datasets.errors import DatasetError
from datasets.mcap_scan import Truncation

__all__ = ["MAGIC", "Connection", "Message", "Rosbag1Scanner"]

MAGIC = b"#ROSBAG V2.0\n"

_OPS = {0x02: "message data", 0x03: "bag header", 0x04: "index data", 0x05: "chunk",
        0x06: "chunk info", 0x07: "connection"}


@dataclasses.dataclass(frozen=True)
class Connection:
    """A ROS 1 connection: id, topic, message type (ROS 1 spelling) and definition."""

    id: int
    topic: str
    msgtype: str
    msgdef: str


@dataclasses.dataclass(frozen=True)
class Message:
    """One message: connection id, receive time (ns), offset of its record, payload."""

    conn: int
    time_ns: int
    offset: int
    data: bytes


def _fields(raw: bytes, where: str) -> dict[str, bytes]:
    """``name=value`` fields of a record header."""
    out: dict[str, bytes] = {}
    pos = 0
    while pos < len(raw):
        if pos + 4 > len(raw):
            raise DatasetError(f"{where}: record header ends inside a field length")
        (n,) = struct.unpack_from("<I", raw, pos)
        pos += 4
        if pos + n > len(raw):
            raise DatasetError(f"{where}: header field of {n} bytes overruns the header")
        name, eq, value = raw[pos:pos + n].partition(b"=")
        if not eq:
            raise DatasetError(f"{where}: header field without '='")
        out[name.decode("ascii", "replace")] = value
        pos += n
    return out


def _u32(fields: dict[str, bytes], name: str, where: str) -> int:
    v = fields.get(name)
    if v is None or len(v) != 4:
        raise DatasetError(f"{where}: field {name!r} missing or not 4 bytes")
    return int(struct.unpack("<I", v)[0])


def _str(fields: dict[str, bytes], name: str, where: str) -> str:
    v = fields.get(name)
    if v is None:
        raise DatasetError(f"{where}: field {name!r} missing")
    return v.decode("utf-8", "replace")


class Rosbag1Scanner:
    """Scan a ROS 1 bag record by record.

    Attributes
    ----------
    connections : dict int -> Connection
        Filled while scanning.
    truncation : Truncation or None
        Where the scan met an incomplete record (None: the file ended on a
        record boundary).
    indexed : bool
        Whether the bag header points to an index (the recorder finished).
    """

    def __init__(self, path: str | pathlib.Path) -> None:
        self.path = pathlib.Path(path)
        self.connections: dict[int, Connection] = {}
        self.truncation: Truncation | None = None
        self.indexed = False

    def messages(self) -> Iterator[Message]:
        """Yield every message in file order.

        Raises
        ------
        DatasetError
            Bad magic or a corrupt record (naming the byte offset).
        """
        self.connections.clear()
        self.truncation = None
        try:
            size = self.path.stat().st_size
            f = self.path.open("rb")
        except OSError as exc:
            raise DatasetError(f"{self.path}: cannot open: {exc.strerror}") from None
        with f:
            yield from self._scan(f, size)

    def _scan(self, f: BinaryIO, size: int) -> Iterator[Message]:
        magic = f.read(13)
        if magic != MAGIC:
            if len(magic) < 13 and MAGIC.startswith(magic):
                self.truncation = Truncation(0, "file ends inside the ROS bag magic")
                return
            raise DatasetError(f"{self.path}: at byte 0: not a ROS 1 bag v2.0 "
                               f"(magic {magic[:13]!r})")
        offset = 13
        first = True
        while offset < size:
            rec = _read_record(f, offset, size)
            if isinstance(rec, str):
                self.truncation = Truncation(offset, rec)
                return
            head, body, nxt = rec
            where = f"{self.path}: at byte {offset}"
            fields = _fields(head, where)
            op_raw = fields.get("op")
            if op_raw is None or len(op_raw) != 1:
                raise DatasetError(f"{where}: record without an op field")
            op = op_raw[0]
            where = f"{where} ({_OPS.get(op, f'op 0x{op:02x}')})"
            if first:
                if op != 0x03:
                    raise DatasetError(f"{where}: first record is not the bag header")
                idx = fields.get("index_pos")
                self.indexed = idx is not None and len(idx) == 8 and \
                    struct.unpack("<Q", idx)[0] > 0
                first = False
            elif op == 0x05:
                yield from self._chunk(fields, body, offset, where)
            elif op == 0x07:
                self._connection(fields, body, where)
            elif op == 0x02:
                yield self._message(fields, body, offset, where)
            offset = nxt

    def _connection(self, fields: dict[str, bytes], body: bytes, where: str) -> None:
        cid = _u32(fields, "conn", where)
        topic = _str(fields, "topic", where)
        conn_fields = _fields(body, where + ", connection header")
        self.connections.setdefault(cid, Connection(
            cid, topic, _str(conn_fields, "type", where),
            conn_fields.get("message_definition", b"").decode("utf-8", "replace")))

    def _message(self, fields: dict[str, bytes], body: bytes, offset: int, where: str
                 ) -> Message:
        cid = _u32(fields, "conn", where)
        t = fields.get("time")
        if t is None or len(t) != 8:
            raise DatasetError(f"{where}: message without an 8-byte time field")
        sec, nsec = struct.unpack("<II", t)
        if cid not in self.connections:
            raise DatasetError(f"{where}: message on unknown connection {cid}")
        return Message(cid, sec * 10**9 + nsec, offset, body)

    def _chunk(self, fields: dict[str, bytes], body: bytes, offset: int, where: str
               ) -> Iterator[Message]:
        comp = _str(fields, "compression", where)
        usize = _u32(fields, "size", where)
        try:
            if comp == "none":
                raw = body
            elif comp == "bz2":
                raw = bz2.decompress(body)
            elif comp == "lz4":
                import lz4.frame

                raw = lz4.frame.decompress(body)
            else:
                raise DatasetError(f"{where}: unknown chunk compression {comp!r}")
        except DatasetError:
            raise
        except Exception as exc:  # decompressors raise their own error types
            raise DatasetError(f"{where}: chunk does not decompress ({comp}): {exc}") from None
        if len(raw) != usize:
            raise DatasetError(f"{where}: chunk holds {len(raw)} bytes, its header says {usize}")
        pos = 0
        out = []
        while pos < len(raw):
            rec = _split(raw, pos)
            if isinstance(rec, str):
                raise DatasetError(f"{where}: record at chunk byte {pos}: {rec}")
            head, rbody, nxt = rec
            inner = f"{where}, record at chunk byte {pos}"
            rf = _fields(head, inner)
            op = rf.get("op", b"\x00")[0]
            if op == 0x07:
                self._connection(rf, rbody, inner)
            elif op == 0x02:
                out.append(self._message(rf, rbody, offset, inner))
            pos = nxt
        yield from out


def _read_record(f: BinaryIO, offset: int, size: int) -> tuple[bytes, bytes, int] | str:
    """(header, data, next offset) of the record at file ``offset``, or why it is incomplete."""
    f.seek(offset)
    if offset + 4 > size:
        return "file ends inside a record's header length"
    (hlen,) = struct.unpack("<I", f.read(4))
    if offset + 4 + hlen + 4 > size:
        return f"record header of {hlen} bytes runs past the end of the file ({size} bytes)"
    head = f.read(hlen)
    (dlen,) = struct.unpack("<I", f.read(4))
    start = offset + 8 + hlen
    if start + dlen > size:
        return f"record data of {dlen} bytes runs past the end of the file ({size} bytes)"
    return head, f.read(dlen), start + dlen


def _split(data: bytes, pos: int) -> tuple[bytes, bytes, int] | str:
    """(header, data, next position) of the record at ``pos``, or why it is incomplete."""
    n = len(data)
    if pos + 4 > n:
        return "file ends inside a record's header length"
    (hlen,) = struct.unpack_from("<I", data, pos)
    if pos + 4 + hlen + 4 > n:
        return f"record header of {hlen} bytes runs past the end"
    head = data[pos + 4:pos + 4 + hlen]
    (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
    start = pos + 8 + hlen
    if start + dlen > n:
        return f"record data of {dlen} bytes runs past the end"
    return head, data[start:start + dlen], start + dlen
