"""Bytes codec of the foothold wire protocol (pure bytes, no sockets).

A frame is a 4-byte preamble followed by one msgpack value::

    b"FH" | version (uint16, little-endian) | msgpack [type, seq, stamp_ns, frame_id, body]

``body`` is a msgpack map whose keys are exactly the fields of the message
type (no key missing, none extra); arrays travel as maps
``{"dtype": "<f8", "shape": [k, 3], "data": <bin>}`` with little-endian
C-order data. A ``FootholdSet`` carries its footholds as one packed table,
an array per field for the whole set (protocol version 2). ``PROTOCOL.md``
beside this file is the normative specification; this module implements it.

:func:`decode` validates everything and raises only
:class:`~foothold_api.errors.DecodeError` (with a reason) on any input, however
malformed: hard caps on total bytes (per message type), string lengths,
container lengths, nesting depth, points, footholds and vertices; exact
dtypes, shapes and finiteness; every invariant of the message constructors
(run by them, or for ``FootholdSet``, its footholds, ``Header`` and
``Request`` by the codec's own batched checks, tested against them).

Examples
--------
>>> from foothold_api.messages import Header, Request
>>> data = encode(Request(Header(seq=7, stamp_ns=10), kind="status"))
>>> data[:4]
b'FH\\x02\\x00'
>>> decode(data)
Request(header=Header(seq=7, stamp_ns=10, frame_id='odom'), kind='status')
>>> decode(data[:-1])  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
foothold_api.errors.DecodeError: malformed msgpack: ...
"""

from __future__ import annotations

import functools
import logging
import math
import struct
import sys
import typing
from collections.abc import Callable, Collection, Iterable
from itertools import accumulate, chain, pairwise
from operator import attrgetter, itemgetter
from typing import Any

import msgpack
import numpy as np

from foothold_api.errors import DecodeError, MessageError
from foothold_api.messages import (
    MESSAGE_TYPES,
    ConvexFoothold,
    ErrorReply,
    FootholdSet,
    Header,
    Message,
    PointCloudFrame,
    Request,
    RequestKind,
    RobotState,
    ServiceStatus,
)

__all__ = [
    "PROTOCOL_VERSION",
    "MAGIC",
    "PREAMBLE_BYTES",
    "MAX_MESSAGE_BYTES",
    "MAX_BYTES_BY_TYPE",
    "MAX_STRING_CHARS",
    "MAX_NESTING",
    "encode",
    "decode",
]

log = logging.getLogger(__name__)

#: Version of the wire format; bumped on every change of the bytes (PROTOCOL.md, "Versioning").
PROTOCOL_VERSION = 2
#: First two bytes of every frame.
MAGIC = b"FH"
_PREAMBLE = struct.Struct("<2sH")
#: Length of the fixed preamble (magic + version).
PREAMBLE_BYTES = _PREAMBLE.size

#: Hard cap on the size of one frame of each message type, bytes.
MAX_BYTES_BY_TYPE: dict[str, int] = {
    # 256 footholds x 64 vertices x (3 + 2 + 1) float64 is 786 kB, plus keys and headers.
    "FootholdSet": 2 * 1024 * 1024,
    "RobotState": 16 * 1024,
    # 4,000,000 float32 points x 3 = 48 MB, plus a small header.
    "PointCloudFrame": 48_000_000 + 64 * 1024,
    "ServiceStatus": 64 * 1024,
    # A 4096-char reason may take 4 UTF-8 bytes per char.
    "ErrorReply": 32 * 1024,
    "Request": 1024,
}
#: Hard cap on any frame, checked before parsing anything.
MAX_MESSAGE_BYTES = max(MAX_BYTES_BY_TYPE.values())
#: Longest string anywhere in a frame (ErrorReply.reason); others have tighter caps.
MAX_STRING_CHARS = 4096
#: Deepest nesting of msgpack containers in any valid frame (frame array > FootholdSet
#: body > foothold table > array map > shape list). The decoder checks the
#: type of every container position against the schema, so anything deeper fails there;
#: the msgpack parser itself stops at its fixed stack limit (1024) before allocating more.
MAX_NESTING = 5
_MAX_CONTAINER_LEN = max(FootholdSet.MAX_FOOTHOLDS, 64)
_MAX_KEY_CHARS = 64
_MAX_DIMS = 2


# --------------------------------------------------------------------------- encode


_LE_F8 = np.dtype("<f8")


def _arr(a: np.ndarray, dtype: str) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _enc_header(h: Header) -> tuple[int, int, str]:
    return h.seq, h.stamp_ns, h.frame_id


#: The packed foothold table of a FootholdSet (PROTOCOL.md, section 3): key, dtype, columns
#: (None for a 1-D array) and which count its rows follow: F footholds, M = sum of
#: ``n_halfspaces``, K = sum of ``n_vertices``. The order is the order of the checks.
_TABLE_FIELDS: tuple[tuple[str, str, int | None, str], ...] = (
    ("id", "<u8", None, "F"),
    ("n_halfspaces", "<u1", None, "F"),
    ("n_vertices", "<u1", None, "F"),
    ("normal", "<f8", 3, "F"),
    ("offset", "<f8", None, "F"),
    ("area_m2", "<f8", None, "F"),
    ("A", "<f8", 2, "M"),
    ("c", "<f8", None, "M"),
    ("vertices", "<f8", 3, "K"),
)
_TABLE_KEYS = frozenset(k for k, *_ in _TABLE_FIELDS)
_FOOTHOLD_ATTRS = attrgetter("normal", "A", "c", "vertices", "foothold_id", "offset", "area_m2")
_FLOAT64 = np.dtype(np.float64)
_NATIVE_LE = sys.byteorder == "little"


def _table_arr(dtype: str, shape: list[int], data: bytes) -> dict[str, Any]:
    return {"dtype": dtype, "shape": shape, "data": data}


def _enc_table(fl: tuple[ConvexFoothold, ...]) -> dict[str, Any]:
    """The packed foothold table of a set: one array per field for all its footholds."""
    F = len(fl)
    if F:
        ns, As, cs, Vs, ids, offsets, areas = zip(*map(_FOOTHOLD_ATTRS, fl), strict=True)
    else:
        ns = As = cs = Vs = ids = offsets = areas = ()
    m_rows, k_rows = list(map(len, cs)), list(map(len, Vs))
    M, K = sum(m_rows), sum(k_rows)
    n_b, a_b, c_b, v_b = _joined_f8((ns, As, cs, Vs), (24 * F, 16 * M, 8 * M, 24 * K))
    return {
        "id": _table_arr("<u8", [F], struct.pack(f"<{F}Q", *ids)),
        "n_halfspaces": _table_arr("<u1", [F], bytes(m_rows)),
        "n_vertices": _table_arr("<u1", [F], bytes(k_rows)),
        "normal": _table_arr("<f8", [F, 3], n_b),
        "offset": _table_arr("<f8", [F], struct.pack(f"<{F}d", *offsets)),
        "area_m2": _table_arr("<f8", [F], struct.pack(f"<{F}d", *areas)),
        "A": _table_arr("<f8", [M, 2], a_b),
        "c": _table_arr("<f8", [M], c_b),
        "vertices": _table_arr("<f8", [K, 3], v_b),
    }


def _joined_f8(groups: tuple[tuple[np.ndarray, ...], ...], nbytes: tuple[int, ...]
               ) -> list[bytes]:
    """Each group of arrays as one ``<f8`` C-order byte string (rows concatenated).

    A message's arrays are C-contiguous native float64 (its constructors make
    them so), so on a little-endian machine their buffers are the wire's bytes
    already and one ``bytes.join`` per group copies them once. Anything else
    (another dtype, a non-contiguous view, a big-endian machine) takes the
    converting path, which writes the same bytes; ``nbytes`` (the expected
    lengths) guards the fast path.
    """
    if _NATIVE_LE and set(map(attrgetter("dtype"), chain.from_iterable(groups))) <= {_FLOAT64}:
        try:
            out = [b"".join(g) for g in groups]  # type: ignore[arg-type]  # ndarray: a buffer
        except (BufferError, TypeError, ValueError):  # a non-contiguous array
            out = []
        if list(map(len, out)) == list(nbytes):
            return out
    return [b"".join(map(_le_f8, g)) for g in groups]


def _le_f8(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=_LE_F8).tobytes()


def _enc_foothold_set(m: FootholdSet) -> dict[str, Any]:
    return {
        "footholds": _enc_table(m.footholds),
        "map_stamp_ns": m.map_stamp_ns,
        "drift_offset_m": float(m.drift_offset_m),
        "drift_sigma_m": float(m.drift_sigma_m),
        "source_age_s": float(m.source_age_s),
        "stage_latency_s": {k: float(v) for k, v in m.stage_latency_s.items()},
    }


def _enc_robot_state(m: RobotState) -> dict[str, Any]:
    return {
        "base_pose": _arr(m.base_pose, "<f8"),
        "base_twist": _arr(m.base_twist, "<f8"),
        "left_foot_pose": _arr(m.left_foot_pose, "<f8"),
        "right_foot_pose": _arr(m.right_foot_pose, "<f8"),
        "stance": m.stance,
        "left_contact": bool(m.left_contact),
        "right_contact": bool(m.right_contact),
    }


def _enc_point_cloud(m: PointCloudFrame) -> dict[str, Any]:
    return {
        "points": _arr(m.points, "<f4"),
        "sensor_pose": _arr(m.sensor_pose, "<f8"),
        "image_shape": None if m.image_shape is None else list(m.image_shape),
    }


def _enc_status(m: ServiceStatus) -> dict[str, Any]:
    return {
        "state": m.state,
        "uptime_s": float(m.uptime_s),
        "counters": dict(m.counters),
        "stage_latency_ms": {k: float(v) for k, v in m.stage_latency_ms.items()},
        "drift_offset_m": float(m.drift_offset_m),
        "drift_sigma_m": float(m.drift_sigma_m),
        "last_foothold_seq": m.last_foothold_seq,
    }


def _enc_error(m: ErrorReply) -> dict[str, Any]:
    return {"code": m.code, "reason": m.reason}


def _enc_request(m: Request) -> dict[str, Any]:
    return {"kind": m.kind}


_ENCODERS: dict[type, tuple[str, Callable[[Any], dict[str, Any]]]] = {
    FootholdSet: ("FootholdSet", _enc_foothold_set),
    RobotState: ("RobotState", _enc_robot_state),
    PointCloudFrame: ("PointCloudFrame", _enc_point_cloud),
    ServiceStatus: ("ServiceStatus", _enc_status),
    ErrorReply: ("ErrorReply", _enc_error),
    Request: ("Request", _enc_request),
}


def encode(msg: Message) -> bytes:
    """Encode a message into one wire frame.

    Parameters
    ----------
    msg : FootholdSet, RobotState, PointCloudFrame, ServiceStatus, ErrorReply or Request
        An already validated message object.

    Returns
    -------
    bytes
        ``b"FH" + version + msgpack([type, seq, stamp_ns, frame_id, body])``.

    Raises
    ------
    MessageError
        If ``msg`` is not a protocol message, or its frame would exceed the
        type's byte cap (``MAX_BYTES_BY_TYPE``), so a sender learns of it
        instead of the receiver silently dropping it.
    """
    entry = _ENCODERS.get(type(msg))
    if entry is None:
        raise MessageError(
            f"encode: {type(msg).__name__} is not a protocol message; "
            f"valid types: {sorted(MESSAGE_TYPES)}"
        )
    name, enc = entry
    seq, stamp_ns, frame_id = _enc_header(msg.header)
    payload = msgpack.packb([name, seq, stamp_ns, frame_id, enc(msg)], use_bin_type=True)
    data = _PREAMBLE.pack(MAGIC, PROTOCOL_VERSION) + payload
    if len(data) > MAX_BYTES_BY_TYPE[name]:
        raise MessageError(
            f"encode: {name} frame of {len(data)} bytes exceeds the cap of "
            f"{MAX_BYTES_BY_TYPE[name]} bytes"
        )
    return data


# --------------------------------------------------------------------------- decode


def _fail(where: str, what: str) -> DecodeError:
    return DecodeError(f"{where}: {what}")


def _expect_map(where: str, v: Any, keys: frozenset[str]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise _fail(where, f"expected a map, got {type(v).__name__}")
    got = set(v)
    if got != keys:
        missing = sorted(keys - got, key=str)
        extra = sorted((repr(k) for k in got - keys), key=str)
        raise _fail(where, f"wrong keys (missing {missing}, unexpected {extra})")
    return v


def _int(where: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(where, f"expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise _fail(where, f"integer {v} outside [{lo}, {hi}]")
    return v


def _float(where: str, v: Any) -> float:
    if not isinstance(v, float):
        raise _fail(where, f"expected a float64, got {type(v).__name__}")
    if not math.isfinite(v):
        raise _fail(where, f"must be finite, got {v!r}")
    return v


def _str(where: str, v: Any, max_chars: int) -> str:
    if not isinstance(v, str):
        raise _fail(where, f"expected a string, got {type(v).__name__}")
    if len(v) > max_chars:
        raise _fail(where, f"string of {len(v)} chars exceeds the cap of {max_chars}")
    return v


def _bool(where: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise _fail(where, f"expected a bool, got {type(v).__name__}")
    return v


_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})


def _array(
    where: str, v: Any, dtype: str, shape: tuple[int | None, ...], max_rows: int
) -> np.ndarray:
    """Decode an array map with exactly ``dtype`` and a shape matching ``shape``.

    ``None`` in ``shape`` is a free leading dimension, capped at ``max_rows``.
    """
    m = _expect_map(where, v, _ARRAY_KEYS)
    if m["dtype"] != dtype:
        raise _fail(where, f"dtype must be {dtype!r}, got {m['dtype']!r}")
    sh = m["shape"]
    if not isinstance(sh, list) or len(sh) != len(shape) or len(sh) > _MAX_DIMS:
        raise _fail(where, f"shape must have {len(shape)} dimensions, got {sh!r}")
    dims = []
    for i, (want, got) in enumerate(zip(shape, sh, strict=True)):
        hi = max_rows if want is None else want
        n = _int(f"{where}.shape[{i}]", got, 0, hi)
        if want is not None and n != want:
            raise _fail(where, f"shape[{i}] must be {want}, got {n}")
        dims.append(n)
    data = m["data"]
    if not isinstance(data, bytes):
        raise _fail(where, f"data must be binary, got {type(data).__name__}")
    itemsize = np.dtype(dtype).itemsize
    expect = itemsize * math.prod(dims)
    if len(data) != expect:
        raise _fail(where, f"data has {len(data)} bytes, shape {dims} needs {expect}")
    return np.frombuffer(data, dtype=dtype).reshape(dims)


def _str_num_map(where: str, v: Any, kind: type) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise _fail(where, f"expected a map, got {type(v).__name__}")
    if len(v) > 64:
        raise _fail(where, f"{len(v)} entries exceed the cap of 64")
    out = {}
    for k, x in v.items():
        key = _str(f"{where} key", k, _MAX_KEY_CHARS)
        if kind is float:
            out[key] = _float(f"{where}[{key!r}]", x)
        else:
            out[key] = _int(f"{where}[{key!r}]", x, -(2**63), 2**63 - 1)
    return out


_MAXV = ConvexFoothold.MAX_VERTICES
_MAXF = FootholdSet.MAX_FOOTHOLDS
#: Tolerance on unit norms, as in foothold_api.messages.
_UNIT_TOL = 1e-6
#: A row whose norm is off 1 by more than the tolerance has a squared norm off 1 by more
#: than this (|r^2 - 1| = |r - 1| (r + 1) > tol (2 - tol)); such rows get the exact check.
_SQ_NORM_BAND = _UNIT_TOL * (2.0 - _UNIT_TOL) - 1e-12
_SQ_LO, _SQ_HI = 1.0 - _SQ_NORM_BAND, 1.0 + _SQ_NORM_BAND
_TABLE = "FootholdSet.footholds"
#: Per column of the table: key, reason prefix, dtype, columns, item size, most rows.
_TABLE_CHECKS = tuple(
    (key, f"{_TABLE}.{key}", dtype, ncols, np.dtype(dtype).itemsize,
     _MAXF if rows == "F" else _MAXF * _MAXV)
    for key, dtype, ncols, rows in _TABLE_FIELDS
)
_TABLE_VALUES = itemgetter(*(key for key, *_ in _TABLE_FIELDS))
_TABLE_DTYPES = tuple(dtype for _, dtype, _, _ in _TABLE_FIELDS)
_GET_DTYPE, _GET_SHAPE, _GET_DATA = itemgetter("dtype"), itemgetter("shape"), itemgetter("data")
_DICT, _LIST, _INT, _BYTES = (frozenset({t}) for t in (dict, list, int, bytes))
#: The columns of a well-formed table (data of each, in _TABLE_FIELDS order), F, M, K.
_Columns = tuple[list[bytes], int, int, int]


def _columns_fast(t: Any) -> _Columns | None:
    """The table's columns when it is well formed, else None.

    Accepts exactly what :func:`_columns_checked` accepts (``test_codec``
    checks it on corrupted tables) in a few C-level passes over all columns
    instead of one column at a time; None hands the table to
    :func:`_columns_checked` for the reason, so errors are the same either way.
    """
    if type(t) is not dict or len(t) != len(_TABLE_KEYS) or t.keys() != _TABLE_KEYS:
        return None
    vals = _TABLE_VALUES(t)
    if set(map(type, vals)) != _DICT or set(map(len, vals)) != {3}:
        return None
    try:  # three keys each, and these three present: exactly the array keys
        dtypes, shapes, datas = (list(map(g, vals)) for g in (_GET_DTYPE, _GET_SHAPE, _GET_DATA))
    except KeyError:
        return None
    if (tuple(dtypes) != _TABLE_DTYPES or set(map(type, shapes)) != _LIST
            or set(map(type, datas)) != _BYTES
            or set(map(type, chain.from_iterable(shapes))) != _INT):
        return None
    nh, nv = datas[1], datas[2]
    F = len(nh)
    if F > _MAXF or len(nv) != F or (F and (min(nh) < 3 or max(nh) > _MAXV
                                            or min(nv) < 3 or max(nv) > _MAXV)):
        return None
    lay = _layout(nh, nv)
    if shapes != lay.shapes or list(map(len, datas)) != lay.nbytes:
        return None
    return datas, F, lay.M, lay.K


def _columns_checked(t: Any) -> _Columns:
    """As :func:`_columns_fast`, one column at a time, raising the first problem found."""
    if type(t) is not dict or t.keys() != _TABLE_KEYS:
        _expect_map(_TABLE, t, _TABLE_KEYS)
    datas: list[bytes] = []
    rows: dict[str, int] = {}
    for key, where, dtype, ncols, itemsize, hi in _TABLE_CHECKS:
        data, rows[key] = _column(where, t[key], dtype, ncols, itemsize, hi)
        datas.append(data)
    F = rows["id"]
    for key in ("n_halfspaces", "n_vertices", "normal", "offset", "area_m2"):
        if rows[key] != F:
            raise _fail(f"{_TABLE}.{key}", f"has {rows[key]} rows, id has {F}")
    nh, nv = datas[1], datas[2]
    for counts, field, what in ((nh, "A", "half-spaces"), (nv, "vertices", "vertices")):
        for j, k in enumerate(counts):
            if not 3 <= k <= _MAXV:
                raise _bad(field, j, f"need 3..{_MAXV} {what}, got {k}")
    M, K = sum(nh), sum(nv)
    for key, want, count in (("A", M, "n_halfspaces"), ("c", M, "n_halfspaces"),
                             ("vertices", K, "n_vertices")):
        if rows[key] != want:
            raise _fail(f"{_TABLE}.{key}", f"has {rows[key]} rows, {count} sum to {want}")
    return datas, F, M, K


def _column(where: str, v: Any, dtype: str, ncols: int | None, itemsize: int, hi: int
            ) -> tuple[bytes, int]:
    """Check an array map of shape ``(rows,)`` or ``(rows, ncols)``, ``rows <= hi``.

    Returns (data, rows) and makes no ndarray (the caller joins the columns);
    on any problem :func:`_array` produces the detailed reason.
    """
    if type(v) is dict and len(v) == 3 and v.keys() == _ARRAY_KEYS and v["dtype"] == dtype:
        sh, data = v["shape"], v["data"]
        if (type(sh) is list and len(sh) == (1 if ncols is None else 2)
                and type(sh[0]) is int and 0 <= sh[0] <= hi
                and (ncols is None or (type(sh[1]) is int and sh[1] == ncols))
                and type(data) is bytes and len(data) == sh[0] * (ncols or 1) * itemsize):
            return data, sh[0]
    arr = _array(where, v, dtype, (None,) if ncols is None else (None, ncols), hi)
    return v["data"], arr.shape[0]  # _array accepted it: the same conditions held


def _bad(field: str, j: int, what: str) -> DecodeError:
    return _fail(f"{_TABLE}[{j}].{field}", what)


class _Layout:
    """Index arrays of one table layout (its ``n_halfspaces`` and ``n_vertices`` bytes).

    Sets of one map update after another mostly repeat a layout, so layouts of
    up to 64 footholds are cached (:func:`_layout`); every array is read-only.
    """

    def __init__(self, nh: bytes, nv: bytes) -> None:
        F = len(nh)
        self.a_idx = [0, *accumulate(nh)]
        self.v_idx = [0, *accumulate(nv)]
        M, K = self.M, self.K = self.a_idx[-1], self.v_idx[-1]
        #: The shape and the byte count of each column, in _TABLE_FIELDS order.
        self.shapes = [[F], [F], [F], [F, 3], [F], [F], [M, 2], [M], [K, 3]]
        self.nbytes = [8 * F, F, F, 24 * F, 8 * F, 8 * F, 16 * M, 8 * M, 24 * K]
        # Starts of the rows of normals (3 wide) then half-spaces (2 wide) in one buffer.
        self.norm_starts = np.concatenate([np.arange(0, 3 * F, 3),
                                           np.arange(3 * F, 3 * F + 2 * M, 2)])
        v_start = np.array(self.v_idx, dtype=np.intp)
        self.v_starts = v_start[:-1]
        # Index of each vertex's successor on its polygon (the last one's is the first).
        nxt = np.arange(1, K + 1)
        nxt[v_start[1:] - 1] = v_start[:-1]
        self.nxt = nxt
        # Where the shoelace terms' factors lie in the set's one buffer (normals, A, c, then
        # the vertices from 3F + 3M): [[x_i, x_next(i)], [y_next(i), y_i]], so one gather
        # gives both products of every vertex.
        x_i = 3 * F + 3 * M + 3 * np.arange(K)
        x_n = 3 * F + 3 * M + 3 * nxt
        self.shoelace_idx = np.array([[x_i, x_n], [x_n + 1, x_i + 1]], dtype=np.intp)
        for a in (self.norm_starts, self.v_starts, self.nxt, self.shoelace_idx):
            a.setflags(write=False)
        # One (m, k) for all footholds: their arrays are the views of one reshape each.
        self.uniform = bool(F) and nh.count(nh[0]) == F and nv.count(nv[0]) == F


@functools.lru_cache(maxsize=32)
def _cached_layout(nh: bytes, nv: bytes) -> _Layout:
    return _Layout(nh, nv)


def _layout(nh: bytes, nv: bytes) -> _Layout:
    """The layout of valid counts (3..64 each); cached up to 64 footholds (<= 32 layouts)."""
    return _cached_layout(nh, nv) if len(nh) <= 64 else _Layout(nh, nv)


def _first_bad_foothold(bad_rows: np.ndarray, starts: list[int]) -> int:
    """Index of the foothold that owns the first True row of ``bad_rows``."""
    row = int(np.flatnonzero(bad_rows)[0])
    return int(np.searchsorted(starts, row, side="right") - 1)


_ALL = np.logical_and.reduce


#: A polygon whose batched doubled area exceeds this times max|x| max|y| of the set has a
#: positive area by the constructor's formula too: either sum of k <= 64 products is within
#: gamma_k k max|x| max|y| of the exact one (gamma_64 = 7.1e-15), so both doubled areas are
#: within 2 gamma_64 64 = 9.1e-13 (times max|x| max|y|) of the exact; 1e-11 leaves margin.
_AREA_GUARD = 1e-11


def _certainly_valid(flat: np.ndarray, F: int, lay: _Layout) -> bool:
    """Whether every foothold of the set surely passes the constructor's array checks.

    A certificate in a few whole-set operations: one sum is finite only if every
    value is; squared norms within :data:`_SQ_NORM_BAND` of 1 have norms within
    the tolerance by any rounding; every n_z positive; doubled areas above the
    rounding bound :data:`_AREA_GUARD`. False (any doubt, including overflow of
    huge finite values) sends the set to :func:`_check_table`, which decides.
    """
    if not math.isfinite(np.add.reduce(flat)):
        return False
    head = flat[:3 * F + 2 * lay.M]
    sq = np.add.reduceat(head * head, lay.norm_starts)
    # All within the band around 1 (finite values: the sum above); 1 -/+ the band are
    # rounded by at most an ulp of 1, far inside the band's 1e-12 margin.
    if not (_SQ_LO <= np.minimum.reduce(sq) and np.maximum.reduce(sq) <= _SQ_HI):
        return False
    if not np.minimum.reduce(flat[2:3 * F:3]) > 0.0:  # n_z of every normal
        return False
    # Twice the signed area of each polygon: sum x_i y_next(i) - sum x_next(i) y_i, the same
    # products summed in the same order as _check_table's; T[0, 0] holds every x, T[1, 1]
    # every y.
    T = flat[lay.shoelace_idx]
    s = np.add.reduceat(T[0] * T[1], lay.v_starts, axis=1)
    m = np.maximum.reduce(np.abs(T), axis=2)
    return bool(np.minimum.reduce(s[0] - s[1]) > _AREA_GUARD * float(m[0, 0]) * float(m[1, 1]))


def _check_table(flat: np.ndarray, F: int, lay: _Layout, ids: tuple[int, ...],
                 offsets: tuple[float, ...], areas: tuple[float, ...]) -> None:
    """Raise the constructor's first reason to reject a foothold of the set, if any.

    The checks and their order are the constructor's: normal finite, normal unit
    with n_z > 0, A / c / vertices finite, A rows unit, counter-clockwise with
    positive area, id in range, offset and area finite; each evaluated for all
    footholds at once, and by the constructor's own formula wherever a batched
    one could round differently (a norm at the tolerance, an area near zero).
    """
    M, K = lay.M, lay.K
    normals = flat[:3 * F].reshape(F, 3)
    A_all = flat[3 * F:3 * F + 2 * M].reshape(M, 2)
    c_all = flat[3 * F + 2 * M:3 * F + 3 * M]
    V_all = flat[3 * F + 3 * M:].reshape(K, 3)
    finite = bool(_ALL(np.isfinite(flat)))
    if not finite:
        fin = _ALL(np.isfinite(normals), axis=1)
        if not _ALL(fin):
            raise _bad("normal", int(np.flatnonzero(~fin)[0]), "contains NaN or inf")
    # Squared norms of the normals and the half-space rows, in one pass; rows in the band
    # where the norm might be off by more than the tolerance get the constructor's formula.
    head = flat[:3 * F + 2 * M]
    sq = np.add.reduceat(head * head, lay.norm_starts)
    suspect = ~(np.abs(sq - 1.0) <= _SQ_NORM_BAND)
    for j in range(F):
        n = normals[j]
        if (suspect[j] or n[2] <= 0.0) and (abs(np.linalg.norm(n) - 1.0) > _UNIT_TOL
                                            or n[2] <= 0.0):
            raise _bad("normal", j, "must be a unit vector with positive z")
    if not finite:
        for arr, field, starts in ((A_all, "A", lay.a_idx), (c_all, "c", lay.a_idx),
                                   (V_all, "vertices", lay.v_idx)):
            fin = np.isfinite(arr)
            if fin.ndim == 2:
                fin = _ALL(fin, axis=1)
            if not _ALL(fin):
                raise _bad(field, _first_bad_foothold(~fin, starts), "contains NaN or inf")
    rows = np.flatnonzero(suspect[F:])
    owners = np.searchsorted(lay.a_idx, rows, side="right") - 1
    for j in dict.fromkeys(owners.tolist()):
        blk = A_all[lay.a_idx[j]:lay.a_idx[j + 1]]
        if np.any(np.abs(np.linalg.norm(blk, axis=1) - 1.0) > _UNIT_TOL):
            raise _bad("A", j, "rows must have unit norm")
    # Twice the signed xy area per polygon: sum x_i y_{i+1} - sum x_{i+1} y_i, where the
    # next of a polygon's last vertex is its first.
    x, y = V_all[:, 0], V_all[:, 1]
    nxt = lay.nxt
    s1 = np.add.reduceat(x * y[nxt], lay.v_starts)
    s2 = np.add.reduceat(x[nxt] * y, lay.v_starts)
    # Surely positive where it exceeds the rounding guard; elsewhere (near zero, negative,
    # non-finite) the constructor's formula decides.
    sure = (s1 - s2) > 1e-9 * (np.abs(s1) + np.abs(s2))
    v_idx = lay.v_idx
    for j in np.flatnonzero(~sure).tolist():
        xs, ys = x[v_idx[j]:v_idx[j + 1]], y[v_idx[j]:v_idx[j + 1]]
        nx = _NEXT_INDEX[v_idx[j + 1] - v_idx[j]]
        exact = float(np.dot(xs, ys[nx]) - np.dot(xs[nx], ys))  # the constructor's formula
        if not exact > 0.0:
            raise _bad("vertices", j, "must be counter-clockwise with positive area")
    for j, i in enumerate(ids):
        if i > 2**63 - 1:
            raise _bad("id", j, f"integer {i} outside [0, {2**63 - 1}]")
    for vals, field in ((offsets, "offset"), (areas, "area_m2")):
        for j, v in enumerate(vals):
            if not math.isfinite(v):
                raise _bad(field, j, f"must be finite, got {v!r}")


def _dec_table(t: Any) -> tuple[ConvexFoothold, ...]:
    """Decode the packed foothold table of a set, checking every invariant of ``ConvexFoothold``.

    The checks are those of ``ConvexFoothold.__post_init__`` with the same
    tolerances, evaluated for all footholds of the set at once on zero-copy,
    read-only views of one buffer: :func:`_certainly_valid` accepts a valid
    set in a few whole-set operations, and any doubt goes to
    :func:`_check_table`, which applies the constructor's checks in its order
    (and its formulas at the edges) and raises the first reason. The objects
    are then assembled without re-running the constructor, whose per-object
    validation costs several times more (a set carries up to 256 footholds).
    ``tests/foothold_api/test_codec.py`` checks on random and corrupted
    footholds that this path accepts exactly what the constructor accepts and
    yields equal objects. A reason names the foothold
    (``FootholdSet.footholds[j].vertices``) or, for a column that does not fit
    the counts, the column (``FootholdSet.footholds.c``).
    """
    datas, F, M, K = _columns_fast(t) or _columns_checked(t)
    if F == 0:
        return ()
    lay = _layout(datas[1], datas[2])
    ids = struct.unpack(f"<{F}Q", datas[0])
    offsets = struct.unpack(f"<{F}d", datas[4])
    areas = struct.unpack(f"<{F}d", datas[5])
    # One buffer of normals, A, c and vertices; zero-copy read-only views of it.
    flat = np.frombuffer(b"".join((datas[3], datas[6], datas[7], datas[8])), dtype="<f8")
    if not (_certainly_valid(flat, F, lay) and max(ids) <= 2**63 - 1
            and all(map(math.isfinite, offsets)) and all(map(math.isfinite, areas))):
        _check_table(flat, F, lay, ids, offsets, areas)
    normals = flat[:3 * F].reshape(F, 3)
    A_all = flat[3 * F:3 * F + 2 * M].reshape(M, 2)
    c_all = flat[3 * F + 2 * M:3 * F + 3 * M]
    V_all = flat[3 * F + 3 * M:].reshape(K, 3)
    # Each foothold's arrays are views of the buffer: of one reshape each when all polygons
    # have the same numbers of rows (iterating it yields the views), else of slices.
    As: Iterable[np.ndarray]
    cs: Iterable[np.ndarray]
    Vs: Iterable[np.ndarray]
    if lay.uniform:
        m0, k0 = M // F, K // F
        As, cs, Vs = A_all.reshape(F, m0, 2), c_all.reshape(F, m0), V_all.reshape(F, k0, 3)
    else:
        a_idx, v_idx = lay.a_idx, lay.v_idx
        As = [A_all[a0:a1] for a0, a1 in pairwise(a_idx)]
        cs = [c_all[a0:a1] for a0, a1 in pairwise(a_idx)]
        Vs = [V_all[v0:v1] for v0, v1 in pairwise(v_idx)]
    new = object.__new__
    out: list[ConvexFoothold] = []
    append = out.append
    for n, off, A, c, V, fid, area in zip(normals, offsets, As, cs, Vs, ids, areas, strict=True):
        f = new(ConvexFoothold)
        f.__dict__.update({"normal": n, "offset": off, "A": A, "c": c, "vertices": V,
                           "foothold_id": fid, "area_m2": area})
        append(f)
    return tuple(out)


_NEXT_INDEX = {k: np.r_[1:k, 0] for k in range(3, _MAXV + 1)}


_FS_KEYS = frozenset({"footholds", "map_stamp_ns", "drift_offset_m", "drift_sigma_m",
                      "source_age_s", "stage_latency_s"})


def _dec_foothold_set(h: Header, body: Any) -> FootholdSet:
    m = _expect_map("FootholdSet", body, _FS_KEYS)
    footholds = _dec_table(m["footholds"])
    map_stamp_ns = _int("FootholdSet.map_stamp_ns", m["map_stamp_ns"], 0, 2**63 - 1)
    drift_offset_m = _float("FootholdSet.drift_offset_m", m["drift_offset_m"])
    drift_sigma_m = _float("FootholdSet.drift_sigma_m", m["drift_sigma_m"])
    source_age_s = _float("FootholdSet.source_age_s", m["source_age_s"])
    if drift_sigma_m < 0 or source_age_s < 0:
        raise _fail("FootholdSet", "drift_sigma_m and source_age_s must be >= 0")
    stage = _str_num_map("FootholdSet.stage_latency_s", m["stage_latency_s"], float)
    # Every check of FootholdSet.__post_init__ has been made above (a Header, <= 256
    # ConvexFoothold in a tuple, stamp range, finite floats, the signs, the latency map):
    # the object is assembled without running them twice.
    fs = object.__new__(FootholdSet)
    fs.__dict__.update(header=h, footholds=footholds, map_stamp_ns=map_stamp_ns,
                       drift_offset_m=drift_offset_m, drift_sigma_m=drift_sigma_m,
                       source_age_s=source_age_s, stage_latency_s=stage)
    return fs


_RS_KEYS = frozenset({"base_pose", "base_twist", "left_foot_pose", "right_foot_pose", "stance",
                      "left_contact", "right_contact"})


def _dec_robot_state(h: Header, body: Any) -> RobotState:
    m = _expect_map("RobotState", body, _RS_KEYS)
    return RobotState(
        header=h,
        base_pose=_array("RobotState.base_pose", m["base_pose"], "<f8", (4, 4), 4),
        base_twist=_array("RobotState.base_twist", m["base_twist"], "<f8", (6,), 6),
        left_foot_pose=_array("RobotState.left_foot_pose", m["left_foot_pose"], "<f8", (4, 4), 4),
        right_foot_pose=_array("RobotState.right_foot_pose", m["right_foot_pose"], "<f8",
                               (4, 4), 4),
        stance=_str("RobotState.stance", m["stance"], 8),  # type: ignore[arg-type]
        left_contact=_bool("RobotState.left_contact", m["left_contact"]),
        right_contact=_bool("RobotState.right_contact", m["right_contact"]),
    )


_PC_KEYS = frozenset({"points", "sensor_pose", "image_shape"})


def _dec_point_cloud(h: Header, body: Any) -> PointCloudFrame:
    m = _expect_map("PointCloudFrame", body, _PC_KEYS)
    shape = m["image_shape"]
    image_shape: tuple[int, int] | None = None
    if shape is not None:
        if not isinstance(shape, list) or len(shape) != 2:
            raise _fail("PointCloudFrame.image_shape",
                        f"expected [rows, cols] or nil, got {shape!r}")
        image_shape = (
            _int("PointCloudFrame.image_shape[0]", shape[0], 1, PointCloudFrame.MAX_POINTS),
            _int("PointCloudFrame.image_shape[1]", shape[1], 1, PointCloudFrame.MAX_POINTS),
        )
    pts = _array("PointCloudFrame.points", m["points"], "<f4", (None, 3),
                 PointCloudFrame.MAX_POINTS)
    return PointCloudFrame(
        header=h,
        points=pts,
        sensor_pose=_array("PointCloudFrame.sensor_pose", m["sensor_pose"], "<f8", (4, 4), 4),
        image_shape=image_shape,
    )


_ST_KEYS = frozenset({"state", "uptime_s", "counters", "stage_latency_ms", "drift_offset_m",
                      "drift_sigma_m", "last_foothold_seq"})


def _dec_status(h: Header, body: Any) -> ServiceStatus:
    m = _expect_map("ServiceStatus", body, _ST_KEYS)
    return ServiceStatus(
        header=h,
        state=_str("ServiceStatus.state", m["state"], 64),
        uptime_s=_float("ServiceStatus.uptime_s", m["uptime_s"]),
        counters=_str_num_map("ServiceStatus.counters", m["counters"], int),
        stage_latency_ms=_str_num_map("ServiceStatus.stage_latency_ms", m["stage_latency_ms"],
                                      float),
        drift_offset_m=_float("ServiceStatus.drift_offset_m", m["drift_offset_m"]),
        drift_sigma_m=_float("ServiceStatus.drift_sigma_m", m["drift_sigma_m"]),
        last_foothold_seq=_int("ServiceStatus.last_foothold_seq", m["last_foothold_seq"], -1,
                               2**63 - 1),
    )


def _dec_error(h: Header, body: Any) -> ErrorReply:
    m = _expect_map("ErrorReply", body, frozenset({"code", "reason"}))
    return ErrorReply(
        header=h,
        code=_str("ErrorReply.code", m["code"], 64),
        reason=_str("ErrorReply.reason", m["reason"], MAX_STRING_CHARS),
    )


_REQUEST_KINDS: tuple[str, ...] = typing.get_args(RequestKind)


def _dec_request(h: Header, body: Any) -> Request:
    m = _expect_map("Request", body, frozenset({"kind"}))
    kind = _str("Request.kind", m["kind"], 32)
    if kind not in _REQUEST_KINDS:
        raise _fail("Request.kind", f"{kind!r} is not one of {list(_REQUEST_KINDS)}")
    # Request.__post_init__ checks just these two (a Header, a known kind): assembled directly.
    req = object.__new__(Request)
    object.__setattr__(req, "__dict__", {"header": h, "kind": kind})
    return req


_DECODERS: dict[str, Callable[[Header, Any], Any]] = {
    "FootholdSet": _dec_foothold_set,
    "RobotState": _dec_robot_state,
    "PointCloudFrame": _dec_point_cloud,
    "ServiceStatus": _dec_status,
    "ErrorReply": _dec_error,
    "Request": _dec_request,
}


def _reject_ext(code: int, data: bytes) -> Any:
    raise DecodeError(f"msgpack extension type {code} is not part of the protocol")


def _check_preamble(data: Any, max_bytes: int) -> None:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"frame: expected bytes, got {type(data).__name__}")
    n = len(data)
    if n > max_bytes:
        raise DecodeError(f"frame: {n} bytes exceed the cap of {max_bytes} bytes")
    if n < PREAMBLE_BYTES + 1:
        raise DecodeError(f"frame: truncated ({n} bytes, need at least {PREAMBLE_BYTES + 1})")
    magic, version = _PREAMBLE.unpack_from(data, 0)
    if magic != MAGIC:
        raise DecodeError(f"frame: bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise DecodeError(
            f"frame: unsupported protocol version {version}, this side speaks {PROTOCOL_VERSION}"
        )


def _check_type_cap(data: bytes | bytearray | memoryview, expect: Collection[str] | None
                    ) -> str:
    """Find the type before parsing and apply its byte cap (and ``expect``); return the type.

    The frame array header is the one-byte fixarray ``0x95`` and the type name
    a fixstr (``0xa0 | length``), as msgpack writes them (PROTOCOL.md, section 2),
    so only ``PointCloudFrame`` frames may be large enough to cost much to parse.
    """
    if len(data) < PREAMBLE_BYTES + 2 or data[PREAMBLE_BYTES] != 0x95 \
            or not 0xa0 <= data[PREAMBLE_BYTES + 1] <= 0xbf:
        raise DecodeError("frame: expected a msgpack fixarray of 5 starting with the type "
                          "as a fixstr")
    n = data[PREAMBLE_BYTES + 1] - 0xa0
    raw = bytes(data[PREAMBLE_BYTES + 2:PREAMBLE_BYTES + 2 + n])
    try:
        name = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise DecodeError(f"frame: type name {raw!r} is not UTF-8") from None
    if name not in MAX_BYTES_BY_TYPE:
        raise DecodeError(f"frame: unknown message type {name!r}; valid: "
                          f"{sorted(MAX_BYTES_BY_TYPE)}")
    if expect is not None and name not in expect:
        raise DecodeError(f"frame: unexpected message type {name!r} here; accepted: "
                          f"{sorted(expect)}")
    if len(data) > MAX_BYTES_BY_TYPE[name]:
        raise DecodeError(f"frame: {len(data)} bytes exceed the {name} cap of "
                          f"{MAX_BYTES_BY_TYPE[name]} bytes")
    return name


def decode(
    data: bytes | bytearray | memoryview,
    *,
    expect: Collection[str] | None = None,
    max_bytes: int | None = None,
) -> Message:
    """Decode and validate one wire frame.

    Parameters
    ----------
    data : bytes
        One frame as produced by :func:`encode`.
    expect : collection of str, optional
        Accepted message type names (for example ``{"Request"}`` on a
        request socket); other valid types are rejected too.
    max_bytes : int, optional
        A tighter byte cap than the type caps of ``MAX_BYTES_BY_TYPE``.

    Returns
    -------
    Message
        The validated message object.

    Raises
    ------
    DecodeError
        For every kind of bad input (and only that type), with a reason
        naming the offending field: not bytes, oversized, truncated, bad
        magic, wrong version, malformed msgpack, unknown or unexpected type,
        missing or extra keys, wrong dtype or shape, exceeded caps, NaN or
        infinite values, or any invariant the message type enforces.
    """
    cap = MAX_MESSAGE_BYTES if max_bytes is None else min(int(max_bytes), MAX_MESSAGE_BYTES)
    _check_preamble(data, cap)
    name = _check_type_cap(data, expect)
    try:
        frame = msgpack.unpackb(
            memoryview(data)[PREAMBLE_BYTES:],
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_str_len=4 * MAX_STRING_CHARS,  # a msgpack limit in UTF-8 bytes, not chars
            max_bin_len=MAX_MESSAGE_BYTES,
            max_array_len=_MAX_CONTAINER_LEN,
            max_map_len=_MAX_CONTAINER_LEN,
            max_ext_len=0,
            ext_hook=_reject_ext,
        )
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on bad bytes
        raise DecodeError(f"malformed msgpack: {type(exc).__name__}: {exc}") from None
    try:
        if name in _NUMERIC_TYPES:
            # Hostile magnitudes (1e300 in a pose) overflow in the invariant checks; the
            # result (inf / NaN) is rejected by them, so the warning itself is noise.
            with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
                return _decode_frame(frame, name)
        return _decode_frame(frame, name)
    except DecodeError:
        raise
    except MessageError as exc:
        raise DecodeError(f"invalid content: {exc}") from None
    except Exception as exc:  # a defect of this decoder; still never escapes as another type
        log.error("decoder defect on a %d-byte frame: %r", len(data), exc)
        raise DecodeError(f"internal decoder error: {type(exc).__name__}: {exc}") from None


#: Types whose validation runs NumPy arithmetic on received values.
_NUMERIC_TYPES = frozenset({"FootholdSet", "RobotState", "PointCloudFrame"})


def _decode_frame(frame: Any, name: str) -> Message:
    """The message of a parsed frame whose type ``name`` :func:`_check_type_cap` read."""
    if type(frame) is not list or len(frame) != 5:
        raise DecodeError("frame: expected a msgpack array [type, seq, stamp_ns, frame_id, body]")
    if frame[0] != name:  # the parsed value of the bytes the type was read from
        raise DecodeError(f"frame: type {frame[0]!r} does not match {name!r}")
    # The checks of Header.__post_init__ (ints in [0, 2**63), a str of <= 128 chars), so the
    # header is assembled without running them twice.
    header = object.__new__(Header)
    object.__setattr__(header, "__dict__", {
        "seq": _int("header.seq", frame[1], 0, 2**63 - 1),
        "stamp_ns": _int("header.stamp_ns", frame[2], 0, 2**63 - 1),
        "frame_id": _str("header.frame_id", frame[3], 128)})
    return _DECODERS[name](header, frame[4])  # type: ignore[no-any-return]
