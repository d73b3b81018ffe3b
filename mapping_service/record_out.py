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
published one to float precision. JSON Lines is the only format: it needs no
library to read, and a recording of the inputs (rosbag2/MCAP, ``datasets``)
plus this file replays and checks a whole session.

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

__all__ = ["SET_FORMAT", "SetWriter", "set_to_json", "set_from_json", "read_sets",
           "RecordOutError"]

#: ``format`` field of every line.
SET_FORMAT = "footholds.sets/1"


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


def read_sets(src: str | pathlib.Path | Iterable[str]) -> list[FootholdSet]:
    """Every set of a record-out file (a last line cut short by a kill is skipped)."""
    lines: Iterable[str]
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
