"""Raw message access to ROS 1 and ROS 2 recordings, with recovery of unfinished MCAP files.

:class:`BagSource` opens a ``.bag`` (ROS 1), a ``.db3`` or ``.mcap`` file, or
a rosbag2 directory, and yields :class:`RawMessage` s of chosen topics in
file order, with a ``deserialize`` that knows the recording's types.

- ROS 1 bags and SQLite rosbag2 storage are read with ``rosbags``; a ROS 1
  bag that rosbags cannot open (no index: the recorder was killed; or
  truncated) is read by :class:`datasets.rosbag1_scan.Rosbag1Scanner` up to
  its last complete chunk.
- MCAP storage is read with :class:`datasets.mcap_scan.McapScanner`, which
  follows the record stream from the start, so a file whose writer was
  killed (no summary or footer; a rosbag2 directory without
  ``metadata.yaml``) is still read up to its last complete chunk. Message
  types come from the schema records in the file (as ``rosbags``' own
  ``AnyReader`` does), with the ROS 2 Jazzy and footholds types as a
  fallback for schemaless channels.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import pathlib
from collections.abc import Collection, Iterator
from typing import Any

from datasets import schema
from datasets.errors import DatasetError
from datasets.mcap_scan import McapScanner, Truncation
from datasets.rosbag1_scan import Rosbag1Scanner

__all__ = ["RawMessage", "BagSource", "resolve_bag_path"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RawMessage:
    """One serialised message: topic, type, log time (ns), bytes and where it is in the file."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes
    where: str


def resolve_bag_path(path: str | pathlib.Path) -> tuple[str, pathlib.Path]:
    """Storage kind (``"rosbag1"``, ``"sqlite3"``, ``"mcap"``) and the file or folder to open.

    A rosbag2 directory resolves to its single storage file when it lacks a
    usable ``metadata.yaml`` (an unfinished recording) or uses MCAP.
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or directory")
    if p.is_file():
        kinds = {".bag": "rosbag1", ".db3": "sqlite3", ".mcap": "mcap"}
        if p.suffix not in kinds:
            raise DatasetError(f"{p}: not a recording (expected .bag, .db3, .mcap or a "
                               f"rosbag2 directory)")
        return kinds[p.suffix], p
    mcaps = sorted(p.glob("*.mcap"))
    db3s = sorted(p.glob("*.db3"))
    if mcaps and db3s:
        raise DatasetError(f"{p}: holds both .mcap and .db3 files; open one of them")
    if len(mcaps) == 1:
        return "mcap", mcaps[0]
    if len(mcaps) > 1:
        return "mcap-split", p
    if db3s:
        if not (p / "metadata.yaml").exists() and len(db3s) == 1:
            return "sqlite3", db3s[0]
        return "sqlite3", p
    raise DatasetError(f"{p}: directory holds no .mcap or .db3 storage file")


def _parse_types(defs: list[tuple[str, str, str]]) -> dict[str, Any]:
    """Parse ``(msgtype, encoding, text)`` definitions into a rosbags types dict."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    typs: dict[str, Any] = {}
    sep = "=" * 80 + "\n"
    for msgtype, enc, text in defs:
        try:
            if enc in ("ros2msg", "ros1msg"):
                typs.update(get_types_from_msg(text, msgtype))
            elif enc in ("ros2idl", "omgidl"):
                parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
                for part in parts:
                    idl = part.split("\n", 1)[1] if part.startswith("IDL: ") else part
                    typs.update(get_types_from_idl(idl))
        except Exception as exc:  # rosbags' parser raises several error types
            raise DatasetError(f"cannot parse the definition of {msgtype!r}: {exc}") from None
    return typs


@functools.lru_cache(maxsize=16)
def _store_for(defs: tuple[tuple[str, str, str], ...], ros1: bool = False) -> Any:
    """A typestore of a recording's definitions; cached (building one compiles code).

    Fallback types fill in what the file does not define (schemaless
    channels, definitions stored without their dependencies): ROS 1 Noetic
    for ROS 1 bags, ROS 2 Jazzy and the footholds types otherwise. The
    file's own definitions win.
    """
    from rosbags.typesys import Stores, get_typestore

    typs = _parse_types(list(defs))
    fallback = get_typestore(Stores.ROS1_NOETIC) if ros1 else schema.typestore()
    for name, fdef in fallback.fielddefs.items():
        typs.setdefault(name, fdef)
    store = get_typestore(Stores.EMPTY)
    store.register(typs)
    return store


def scanner_end(path: pathlib.Path) -> int:
    """Size of a file in bytes (where an unindexed bag ends)."""
    return path.stat().st_size


class BagSource:
    """A recording opened for reading raw messages.

    Parameters
    ----------
    path : path-like
        ``.bag``, ``.db3``, ``.mcap`` or a rosbag2 directory.
    strict : bool
        Raise on an unfinished (truncated) MCAP file instead of reading up to
        its last complete chunk.

    Attributes
    ----------
    topics : dict str -> str
        Topic name -> message type, after the first call to :meth:`messages`
        for MCAP files (channels can appear anywhere in the stream), right
        away for the others.
    truncation : Truncation or None
        For MCAP files: where the last scan found the file unfinished.
    """

    def __init__(self, path: str | pathlib.Path, *, strict: bool = False) -> None:
        self.kind, self.file = resolve_bag_path(path)
        self.path = pathlib.Path(path)
        self.strict = strict
        self.truncation: Truncation | None = None
        self.topics: dict[str, str] = {}
        self._store: Any = None
        self._is_ros1 = self.kind == "rosbag1"
        if self.kind == "mcap-split":
            raise DatasetError(f"{self.path}: split MCAP recordings (several .mcap files) are "
                               f"not supported; open each file")
        self._ros1_scan = False
        if self.kind == "mcap":
            self._scan_types()
        elif self.kind == "rosbag1":
            try:
                self._open_rosbags()
            except DatasetError as exc:
                # Unindexed (killed recorder) or truncated: read the record stream.
                log.info("%s; scanning the bag from the start", exc)
                self._ros1_scan = True
                self._scan_types_ros1()
        else:
            self._open_rosbags()

    # -- rosbags-backed kinds ------------------------------------------------------

    def _open_rosbags(self) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        default = get_typestore(Stores.ROS1_NOETIC if self._is_ros1 else Stores.ROS2_JAZZY)
        try:
            with AnyReader([self.file], default_typestore=default) as reader:
                self.topics = {c.topic: c.msgtype for c in reader.connections}
        except FileNotFoundError as exc:
            raise DatasetError(f"{self.file}: {exc}") from None
        except Exception as exc:  # rosbags raises its own error types per storage
            raise DatasetError(f"{self.file}: cannot open {self.kind} recording: {exc}") from None

    def _rosbags_messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        default = get_typestore(Stores.ROS1_NOETIC if self._is_ros1 else Stores.ROS2_JAZZY)
        counts: dict[str, int] = {}
        try:
            with AnyReader([self.file], default_typestore=default) as reader:
                self._store = reader.typestore
                conns = [c for c in reader.connections if c.topic in topics]
                if not conns:
                    return
                for conn, stamp, raw in reader.messages(connections=conns):
                    n = counts.get(conn.topic, 0)
                    counts[conn.topic] = n + 1
                    yield RawMessage(conn.topic, conn.msgtype, int(stamp), bytes(raw),
                                     f"{self.file}: {conn.topic} message {n}")
        except DatasetError:
            raise
        except Exception as exc:
            done = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())) or "none"
            raise DatasetError(f"{self.file}: {self.kind} recording broke after messages "
                               f"({done}): {exc}") from None

    # -- ROS 1 bags that rosbags cannot open -----------------------------------------

    def _report_truncation(self) -> None:
        if self.truncation is None:
            return
        text = (f"{self.file}: unfinished recording, truncated at byte "
                f"{self.truncation.offset}: {self.truncation.reason}")
        if self.strict:
            raise DatasetError(text)
        log.warning("%s; reading up to the last complete chunk", text)

    def _scan_types_ros1(self) -> None:
        from rosbags.typesys.msg import normalize_msgtype

        scanner = Rosbag1Scanner(self.file)
        for _ in scanner.messages():
            pass
        defs = tuple(sorted({(normalize_msgtype(c.msgtype), "ros1msg", c.msgdef)
                             for c in scanner.connections.values() if c.msgdef}))
        try:
            self._store = _store_for(defs, ros1=True)
        except DatasetError as exc:
            raise DatasetError(f"{self.file}: {exc}") from None
        except Exception as exc:  # rosbags' code generation on odd definitions
            raise DatasetError(f"{self.file}: cannot build the message types: {exc}") from None
        self.topics = {c.topic: normalize_msgtype(c.msgtype)
                       for c in scanner.connections.values()}
        self.truncation = scanner.truncation
        if self.truncation is None and not scanner.indexed:
            self.truncation = Truncation(scanner_end(self.file), "bag has no index "
                                         "(the recorder did not finish)")
        self._report_truncation()

    def _ros1_messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        from rosbags.typesys.msg import normalize_msgtype

        scanner = Rosbag1Scanner(self.file)
        counts: dict[str, int] = {}
        for m in scanner.messages():
            c = scanner.connections[m.conn]
            if c.topic not in topics:
                continue
            n = counts.get(c.topic, 0)
            counts[c.topic] = n + 1
            yield RawMessage(c.topic, normalize_msgtype(c.msgtype), m.time_ns, m.data,
                             f"{self.file}: {c.topic} message {n} (chunk at byte {m.offset})")

    # -- MCAP ---------------------------------------------------------------------

    def _scan_types(self) -> None:
        """First scan: channels and schemas only (cheap next to decoding messages)."""
        scanner = McapScanner(self.file)
        for _ in scanner.messages():
            pass
        if scanner.profile and scanner.profile != "ros2":
            log.warning("%s: MCAP profile %r, expected 'ros2'", self.file, scanner.profile)
        self._set_mcap_types(scanner)
        self.truncation = scanner.truncation
        self._report_truncation()

    def _set_mcap_types(self, scanner: McapScanner) -> None:
        defs = tuple(sorted((s.name, s.encoding, s.data.decode("utf-8", "replace"))
                            for s in scanner.schemas.values() if s.data))
        try:
            self._store = _store_for(defs)
        except DatasetError as exc:
            raise DatasetError(f"{self.file}: {exc}") from None
        except Exception as exc:  # rosbags' code generation on odd definitions
            raise DatasetError(f"{self.file}: cannot build the message types: {exc}") from None
        self.topics = {}
        for ch in scanner.channels.values():
            if ch.message_encoding != "cdr":
                raise DatasetError(f"{self.file}: topic {ch.topic!r} uses encoding "
                                   f"{ch.message_encoding!r}; only cdr is supported")
            msgtype = scanner.schemas[ch.schema_id].name if ch.schema_id else ""
            self.topics[ch.topic] = msgtype

    def _mcap_messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        scanner = McapScanner(self.file)
        counts: dict[str, int] = {}
        for m in scanner.messages():
            ch = scanner.channels[m.channel_id]
            if ch.topic not in topics:
                continue
            n = counts.get(ch.topic, 0)
            counts[ch.topic] = n + 1
            msgtype = scanner.schemas[ch.schema_id].name if ch.schema_id else ""
            yield RawMessage(ch.topic, msgtype, m.log_time_ns, m.data,
                             f"{self.file}: {ch.topic} message {n} (record at byte {m.offset})")
        self.truncation = scanner.truncation

    # -- public ---------------------------------------------------------------------

    def messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        """Yield the messages of ``topics`` in file order."""
        wanted = set(topics)
        if self.kind == "mcap":
            yield from self._mcap_messages(wanted)
        elif self._ros1_scan:
            yield from self._ros1_messages(wanted)
        else:
            yield from self._rosbags_messages(wanted)

    def deserialize(self, raw: RawMessage) -> Any:
        """Decode a message; a failure names the file, topic and position."""
        if not raw.msgtype:
            raise DatasetError(f"{raw.where}: topic has no message type (schemaless channel)")
        try:
            if self._is_ros1:
                return self._store.deserialize_ros1(raw.data, raw.msgtype)
            return self._store.deserialize_cdr(raw.data, raw.msgtype)
        except Exception as exc:  # rosbags raises SerdeError, struct.error, IndexError...
            raise DatasetError(f"{raw.where}: cannot decode {raw.msgtype}: "
                               f"{type(exc).__name__}: {exc}") from None
