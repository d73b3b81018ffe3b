"""``footholds map --record-out FILE``: every published ``FootholdSet`` to a JSON Lines file.

One JSON object per line, in publication order, flushed per line (a killed
service leaves every complete line readable)::

    {"format": "footholds.sets/1", "seq": 12, "stamp_ns": ..., "frame_id": "odom",
     "map_stamp_ns": ..., "drift_offset_m": 0.012, "drift_sigma_m": 0.003,
     "source_age_s": 0.004, "stage_latency_s": {"map_update": 0.005, ...},
     "footholds": [{"id": 3, "normal": [nx, ny, nz], "offset_m": b, "area_m2": a,
                    "vertices": [[x, y, z], ...]}, ...]}

Vertices are counter-clockwise seen from above; the half-spaces are rebuilt
from them on reading (:func:`read_sets`), so a read set equals the
published one to float precision. JSON Lines needs no library to read, and
a recording of the inputs (rosbag2/MCAP, ``datasets``) plus this file
replays and checks a whole session.

MCAP (``footholds map --record-out DIR --record-format mcap``,
:class:`McapSetWriter`): a rosbag2 folder with MCAP storage (written with
``rosbags``, as the ``datasets`` recordings are) holding one topic,
:data:`SETS_TOPIC` (``/footholds/sets``), of ``std_msgs/msg/String``
messages whose ``data`` is exactly the JSON object of a line above, logged
at the set's publication stamp. Any MCAP tool lists and plays it (Foxglove,
``ros2 bag``); each set closes its MCAP chunk and flushes, so a killed
service leaves every set before the last one readable (:func:`read_sets`
scans an unfinished file up to its last complete chunk, through
``datasets.rosbag_io.BagSource``).

Examples
--------
>>> import io
>>> from foothold_api.messages import ConvexFoothold, FootholdSet, Header
>>> sq = [[0, 0], [1, 0], [1, 1], [0, 1]]
>>> fs = FootholdSet(Header(seq=4), (ConvexFoothold.from_polygon(sq, (0, 0, 1), 0.1, 7),))
>>> buf = io.StringIO()
>>> SetWriter(buf).write(fs)
>>> back = read_sets(io.StringIO(buf.getvalue()))
>>> back[0].header.seq, back[0].footholds[0].foothold_id, float(back[0].footholds[0].vertices[0, 2])
(4, 7, 0.1)
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Iterable
from typing import IO, Any

from foothold_api.errors import FootholdsError
from foothold_api.messages import ConvexFoothold, FootholdSet, Header

__all__ = ["SET_FORMAT", "SETS_TOPIC", "SetWriter", "McapSetWriter", "open_set_writer",
           "set_to_json", "set_from_json", "read_sets", "RecordOutError"]

#: ``format`` field of every line.
SET_FORMAT = "footholds.sets/1"
#: Topic of the sets in an MCAP record-out folder.
SETS_TOPIC = "/footholds/sets"
_STRING_TYPE = "std_msgs/msg/String"


class RecordOutError(FootholdsError, ValueError):
    """A record-out file cannot be written or a line cannot be read back."""


def set_to_json(fs: FootholdSet) -> dict[str, Any]:
    """One set as a plain-JSON object (see the module docstring)."""
    return {
        "format": SET_FORMAT,
        "seq": fs.header.seq,
        "stamp_ns": fs.header.stamp_ns,
        "frame_id": fs.header.frame_id,
        "map_stamp_ns": fs.map_stamp_ns,
        "drift_offset_m": fs.drift_offset_m,
        "drift_sigma_m": fs.drift_sigma_m,
        "source_age_s": fs.source_age_s,
        "stage_latency_s": dict(fs.stage_latency_s),
        "footholds": [{"id": f.foothold_id, "normal": f.normal.tolist(), "offset_m": f.offset,
                       "area_m2": f.area_m2, "vertices": f.vertices.tolist()}
                      for f in fs.footholds],
    }


def set_from_json(d: dict[str, Any]) -> FootholdSet:
    """The :class:`FootholdSet` of one line; raises :class:`RecordOutError` when malformed."""
    try:
        if d.get("format") != SET_FORMAT:
            raise RecordOutError(f"unknown format {d.get('format')!r}, expected {SET_FORMAT!r}")
        fl = tuple(ConvexFoothold.from_polygon([v[:2] for v in f["vertices"]], f["normal"],
                                               f["offset_m"], foothold_id=int(f["id"]))
                   for f in d["footholds"])
        return FootholdSet(Header(seq=int(d["seq"]), stamp_ns=int(d["stamp_ns"]),
                                  frame_id=str(d["frame_id"])),
                           footholds=fl, map_stamp_ns=int(d["map_stamp_ns"]),
                           drift_offset_m=float(d["drift_offset_m"]),
                           drift_sigma_m=float(d["drift_sigma_m"]),
                           source_age_s=float(d["source_age_s"]),
                           stage_latency_s={str(k): float(v)
                                            for k, v in d["stage_latency_s"].items()})
    except RecordOutError:
        raise
    except (KeyError, TypeError, ValueError, FootholdsError) as exc:
        raise RecordOutError(f"malformed set line: {exc}") from exc


class SetWriter:
    """Append sets to a JSON Lines stream, one flushed line each.

    Parameters
    ----------
    out : path or text stream
        A path is created (or truncated); a stream is written as is.
    """

    def __init__(self, out: str | pathlib.Path | IO[str]) -> None:
        if isinstance(out, str | pathlib.Path):
            try:
                self._f: IO[str] = open(out, "w", encoding="utf-8")  # noqa: SIM115
            except OSError as exc:
                raise RecordOutError(f"--record-out {out}: {exc}") from exc
            self._own = True
        else:
            self._f = out
            self._own = False
        self.n_written = 0

    def write(self, fs: FootholdSet) -> None:
        """Write one set."""
        self._f.write(json.dumps(set_to_json(fs), separators=(",", ":")) + "\n")
        self._f.flush()
        self.n_written += 1

    __call__ = write

    def close(self) -> None:
        """Close the file (if this writer opened it)."""
        if self._own:
            self._f.close()

    def __enter__(self) -> SetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class McapSetWriter:
    """Append sets to a rosbag2/MCAP folder, one ``std_msgs/String`` message each (see above).

    Parameters
    ----------
    path : path-like
        The folder to create (it must not exist; the MCAP file inside is
        ``<name>.mcap``, next to rosbags' ``metadata.yaml``, written on close).
    """

    def __init__(self, path: str | pathlib.Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = pathlib.Path(path)
        if self.path.exists():
            raise RecordOutError(f"--record-out {self.path}: exists already (an MCAP record-out "
                                 f"is a new folder)")
        self._store = get_typestore(Stores.ROS2_JAZZY)
        try:
            self._writer: Any = Writer(self.path, version=Writer.VERSION_LATEST,
                                       storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except Exception as exc:  # rosbags raises its own WriterError, OSError...
            raise RecordOutError(f"--record-out {self.path}: {exc}") from exc
        self._conn = self._writer.add_connection(SETS_TOPIC, _STRING_TYPE,
                                                 typestore=self._store)
        self._last_ns = 0
        self.n_written = 0

    def write(self, fs: FootholdSet) -> None:
        """Write one set (log time: its header stamp, kept non-decreasing) and flush it."""
        if self._writer is None:
            raise RecordOutError(f"{self.path}: writer is closed")
        text = json.dumps(set_to_json(fs), separators=(",", ":"))
        msg = self._store.types[_STRING_TYPE](data=text)
        self._last_ns = max(self._last_ns, int(fs.header.stamp_ns))
        self._writer.write(self._conn, self._last_ns,
                           self._store.serialize_cdr(msg, _STRING_TYPE))
        self._flush()
        self.n_written += 1

    __call__ = write

    def _flush(self) -> None:
        # rosbags buffers a chunk up to 1 MiB; close it so the set is on disk now.
        from datasets.recorder import flush_mcap_writer

        flush_mcap_writer(self._writer)

    def close(self) -> None:
        """Finish the MCAP file (summary, footer) and write ``metadata.yaml``; idempotent."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def __enter__(self) -> McapSetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_set_writer(path: str | pathlib.Path, fmt: str = "jsonl") -> SetWriter | McapSetWriter:
    """The writer of ``--record-out PATH --record-format FMT`` (``"jsonl"`` or ``"mcap"``)."""
    if fmt == "jsonl":
        return SetWriter(path)
    if fmt == "mcap":
        return McapSetWriter(path)
    raise RecordOutError(f"--record-format {fmt!r}: expected 'jsonl' or 'mcap'")


def _mcap_lines(path: pathlib.Path) -> list[str]:
    from datasets.errors import DatasetError
    from datasets.rosbag_io import BagSource

    try:
        src = BagSource(path)
        return [src.deserialize(raw).data for raw in src.messages([SETS_TOPIC])]
    except DatasetError as exc:
        raise RecordOutError(f"{path}: {exc}") from exc


def read_sets(src: str | pathlib.Path | Iterable[str]) -> list[FootholdSet]:
    """Every set of a record-out file or MCAP folder (a last line cut short by a kill is skipped).
    """
    lines: Iterable[str]
    if isinstance(src, str | pathlib.Path) and (pathlib.Path(src).is_dir()
                                                or str(src).endswith(".mcap")):
        return [set_from_json(json.loads(t)) for t in _mcap_lines(pathlib.Path(src))]
    if isinstance(src, str | pathlib.Path):
        lines = pathlib.Path(src).read_text(encoding="utf-8").splitlines()
    else:
        lines = list(src)
    lines = [ln for ln in lines if ln.strip()]
    out: list[FootholdSet] = []
    for i, ln in enumerate(lines):
        try:
            d = json.loads(ln)
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:
                break  # an unfinished last line
            raise RecordOutError(f"line {i + 1}: not JSON: {exc}") from exc
        out.append(set_from_json(d))
    return out
