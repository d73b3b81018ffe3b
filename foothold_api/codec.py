"""Bytes codec of the foothold wire protocol (pure bytes, no sockets).

A frame is a 6-byte preamble followed by one msgpack value::

    b"FH" | version (uint16, little-endian) | msgpack [type, seq, stamp_ns, frame_id, body]

``body`` is a msgpack map whose keys are exactly the fields of the message
type (no key missing, none extra); arrays travel as maps
``{"dtype": "<f8", "shape": [k, 3], "data": <bin>}`` with little-endian
C-order data. ``PROTOCOL.md`` beside this file is the normative
specification; this module implements it.

:func:`decode` validates everything and raises only
:class:`~foothold_api.errors.DecodeError` (with a reason) on any input, however
malformed: hard caps on total bytes (per message type), string lengths,
container lengths, nesting depth, points, footholds and vertices; exact
dtypes, shapes and finiteness (through the message constructors).

Examples
--------
>>> from foothold_api.messages import Header, Request
>>> data = encode(Request(Header(seq=7, stamp_ns=10), kind="status"))
>>> data[:4]
b'FH\\x01\\x00'
>>> decode(data)
Request(header=Header(seq=7, stamp_ns=10, frame_id='odom'), kind='status')
>>> decode(data[:-1])  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
foothold_api.errors.DecodeError: malformed msgpack: ...
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable, Collection
from itertools import accumulate, chain
from operator import itemgetter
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
PROTOCOL_VERSION = 1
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
#: body > footholds list > foothold map > array map > shape list). The decoder checks the
#: type of every container position against the schema, so anything deeper fails there;
#: the msgpack parser itself stops at its fixed stack limit (1024) before allocating more.
MAX_NESTING = 6
_MAX_CONTAINER_LEN = max(FootholdSet.MAX_FOOTHOLDS, 64)
_MAX_TYPE_CHARS = 32
_MAX_KEY_CHARS = 64
_MAX_DIMS = 2

_U64_MAX = 2**64 - 1


# --------------------------------------------------------------------------- encode


_LE_F8 = np.dtype("<f8")


def _arr(a: np.ndarray, dtype: str) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _f8(a: np.ndarray) -> dict[str, Any]:
    """``_arr(a, "<f8")``; a message's arrays are float64 already, so usually one copy."""
    if a.dtype != _LE_F8:
        return _arr(a, "<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}  # C order


def _enc_header(h: Header) -> tuple[int, int, str]:
    return h.seq, h.stamp_ns, h.frame_id


def _enc_foothold(f: ConvexFoothold) -> dict[str, Any]:
    return {
        "id": f.foothold_id,
        "normal": _f8(f.normal),
        "offset": float(f.offset),
        "A": _f8(f.A),
        "c": _f8(f.c),
        "vertices": _f8(f.vertices),
        "area_m2": float(f.area_m2),
    }


def _enc_foothold_set(m: FootholdSet) -> dict[str, Any]:
    return {
        "footholds": [_enc_foothold(f) for f in m.footholds],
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


_FOOTHOLD_KEYS = frozenset({"id", "normal", "offset", "A", "c", "vertices", "area_m2"})
_MAXV = ConvexFoothold.MAX_VERTICES
#: Tolerance on unit norms, as in foothold_api.messages.
_UNIT_TOL = 1e-6
_NEXT_INDEX = {k: np.r_[1:k, 0] for k in range(3, _MAXV + 1)}
#: ids, offsets, areas; the normal, A, c and vertices data of all footholds, in that order;
#: half-space and vertex rows per foothold.
_Columns = tuple[list[int], list[float], list[float], bytes, list[int], list[int]]


def _raw_rows(where: str, v: Any, dtype: str, ncols: int | None, lo: int, hi: int
              ) -> tuple[bytes, int]:
    """Check an array map of shape ``(rows,)`` or ``(rows, ncols)``; return (data, rows).

    ``lo <= rows <= hi``. Makes no ndarray (the caller batches the data); on
    any problem :func:`_array` produces the detailed reason.
    """
    ndim = 1 if ncols is None else 2
    if type(v) is dict and len(v) == 3 and v.keys() == _ARRAY_KEYS and v["dtype"] == dtype:
        sh, data = v["shape"], v["data"]
        if (type(sh) is list and len(sh) == ndim and type(sh[0]) is int and lo <= sh[0] <= hi
                and (ncols is None or (type(sh[1]) is int and sh[1] == ncols))
                and type(data) is bytes and len(data) == sh[0] * (ncols or 1) * 8):
            return data, sh[0]
    arr = _array(where, v, dtype, (None,) if ncols is None else (None, ncols), hi)
    raise _fail(where, f"need {lo}..{hi} rows, got {arr.shape[0]}")


_FOOTHOLD_FIELDS = itemgetter("id", "normal", "offset", "A", "c", "vertices", "area_m2")
_ARRAY_FIELDS = itemgetter("dtype", "shape", "data")
_F8 = frozenset({"<f8"})
_INT = frozenset({int})
_FLOAT = frozenset({float})
_DICT = frozenset({dict})
_LIST = frozenset({list})
_BYTES = frozenset({bytes})


def _same(values: Any, kind: frozenset[Any]) -> bool:
    """Whether every item of ``values`` has exactly the type in ``kind`` (no subclasses)."""
    return set(map(type, values)) == kind


def _columns_fast(fl: list[Any]) -> _Columns | None:
    """The footholds' fields as columns when every foothold is well formed, else None.

    Accepts exactly what :func:`_columns_checked` accepts (``test_codec`` checks it
    on corrupted footholds), in C-level ``map`` / ``set`` passes over all footholds
    instead of a Python loop over them; None hands the set to
    :func:`_columns_checked` for the reason, so errors are the same either way.
    """
    F = len(fl)
    if not _same(fl, _DICT) or set(map(len, fl)) != {len(_FOOTHOLD_KEYS)}:
        return None
    ids, nm, offsets, As, cs, Vs, areas = zip(*map(_FOOTHOLD_FIELDS, fl), strict=True)
    if not _same(ids, _INT) or min(ids) < 0 or max(ids) > 2**63 - 1:
        return None
    if not (_same(offsets, _FLOAT) and _same(areas, _FLOAT)
            and all(map(math.isfinite, offsets)) and all(map(math.isfinite, areas))):
        return None
    # Every array map of every foothold: {"dtype": "<f8", "shape": [int, ...], "data": bin}.
    arrays = nm + As + cs + Vs
    if not _same(arrays, _DICT) or set(map(len, arrays)) != {3}:
        return None
    dtypes, shapes, datas = zip(*map(_ARRAY_FIELDS, arrays), strict=True)
    if (set(dtypes) != _F8 or not _same(shapes, _LIST) or not _same(datas, _BYTES)
            or not _same(chain.from_iterable(shapes), _INT)):
        return None
    # Shapes: normal [3], A [m, 2], c [m], vertices [k, 3], with 3 <= m, k <= MAX_VERTICES.
    s_n, s_a, s_c, s_v = shapes[:F], shapes[F:2 * F], shapes[2 * F:3 * F], shapes[3 * F:]
    if set(map(tuple, s_n)) != {(3,)} or set(map(len, s_a)) != {2} \
            or set(map(len, s_c)) != {1} or set(map(len, s_v)) != {2}:
        return None
    m_rows, a_cols = zip(*s_a, strict=True)
    (c_rows,) = zip(*s_c, strict=True)
    k_rows, v_cols = zip(*s_v, strict=True)
    if (set(a_cols) != {2} or set(v_cols) != {3} or c_rows != m_rows
            or min(m_rows) < 3 or max(m_rows) > _MAXV or min(k_rows) < 3 or max(k_rows) > _MAXV):
        return None
    want = [24] * F + [16 * m for m in m_rows] + [8 * m for m in m_rows] + [24 * k for k in k_rows]
    if list(map(len, datas)) != want:
        return None
    return list(ids), list(offsets), list(areas), b"".join(datas), list(m_rows), list(k_rows)


def _columns_checked(fl: list[Any]) -> _Columns:
    """As :func:`_columns_fast`, one foothold at a time, raising the first problem found."""
    ids: list[int] = []
    offsets: list[float] = []
    areas: list[float] = []
    nb: list[bytes] = []
    ab: list[bytes] = []
    cb: list[bytes] = []
    vb: list[bytes] = []
    m_rows: list[int] = []
    k_rows: list[int] = []
    for i, v in enumerate(fl):
        w = f"FootholdSet.footholds[{i}]"
        if type(v) is not dict or v.keys() != _FOOTHOLD_KEYS:
            _expect_map(w, v, _FOOTHOLD_KEYS)
        d, _ = _raw_rows(f"{w}.normal", v["normal"], "<f8", None, 3, 3)
        nb.append(d)
        d, m = _raw_rows(f"{w}.A", v["A"], "<f8", 2, 3, _MAXV)
        ab.append(d)
        d, mc = _raw_rows(f"{w}.c", v["c"], "<f8", None, 0, _MAXV)
        if mc != m:
            raise _fail(f"{w}.c", f"has {mc} rows, A has {m}")
        cb.append(d)
        d, k = _raw_rows(f"{w}.vertices", v["vertices"], "<f8", 3, 3, _MAXV)
        vb.append(d)
        m_rows.append(m)
        k_rows.append(k)
        offsets.append(_float(f"{w}.offset", v["offset"]))
        areas.append(_float(f"{w}.area_m2", v["area_m2"]))
        ids.append(_int(f"{w}.id", v["id"], 0, 2**63 - 1))
    return ids, offsets, areas, b"".join(nb + ab + cb + vb), m_rows, k_rows


def _row_norms(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a, axis=1)`` of a real 2-D array, by its own formula, minus overhead."""
    return np.sqrt(np.add.reduce(a * a, axis=1))


def _first_bad_foothold(bad_rows: np.ndarray, starts: list[int]) -> int:
    """Index of the foothold that owns the first True row of ``bad_rows``."""
    row = int(np.flatnonzero(bad_rows)[0])
    return int(np.searchsorted(starts, row, side="right") - 1)


def _dec_footholds(fl: list[Any]) -> tuple[ConvexFoothold, ...]:
    """Decode the footholds of a set, checking every invariant of ``ConvexFoothold``.

    The checks are those of ``ConvexFoothold.__post_init__`` with the same
    tolerances, evaluated for all footholds of the set at once on zero-copy,
    read-only arrays; the objects are then assembled without re-running the
    constructor, whose per-object validation costs several times more (a
    set carries up to 256 footholds). Where a batched sum could round
    differently from the constructor's (a polygon area near zero), the
    constructor's own formula decides. ``tests/foothold_api/test_codec.py``
    checks on random and corrupted footholds that this path accepts exactly
    what the constructor accepts and yields equal objects.
    """
    F = len(fl)
    if F == 0:
        return ()
    try:
        cols = _columns_fast(fl)
    except (KeyError, TypeError):  # a missing key, an unhashable dtype: let the slow path say
        cols = None
    if cols is None:
        cols = _columns_checked(fl)
    ids, offsets, areas, data, m_rows, k_rows = cols
    # One buffer, four zero-copy read-only views: one finiteness pass for all fields.
    M, K = sum(m_rows), sum(k_rows)
    flat = np.frombuffer(data, dtype="<f8")
    normals = flat[:3 * F].reshape(F, 3)
    A_all = flat[3 * F:3 * F + 2 * M].reshape(M, 2)
    c_all = flat[3 * F + 2 * M:3 * F + 3 * M]
    V_all = flat[3 * F + 3 * M:].reshape(K, 3)
    a_idx = [0, *accumulate(m_rows)]
    v_idx = [0, *accumulate(k_rows)]
    v_start = np.array(v_idx, dtype=np.intp)

    def bad(field: str, j: int, what: str) -> DecodeError:
        return _fail(f"FootholdSet.footholds[{j}].{field}", what)

    # The checks and their order (which error a frame with several gets) are the
    # constructor's: normal finite, normal unit with n_z > 0, A / c / vertices finite,
    # A rows unit, counter-clockwise with positive area.
    finite = bool(np.isfinite(flat).all())
    if not finite:
        fin = np.isfinite(normals).all(axis=1)
        if not fin.all():
            raise bad("normal", int(np.flatnonzero(~fin)[0]), "contains NaN or inf")
    nn = _row_norms(normals)
    badn = (np.abs(nn - 1.0) > _UNIT_TOL) | (normals[:, 2] <= 0.0)
    if badn.any():
        raise bad("normal", int(np.flatnonzero(badn)[0]), "must be a unit vector with positive z")
    if not finite:
        for arr, field, starts in ((A_all, "A", a_idx), (c_all, "c", a_idx),
                                   (V_all, "vertices", v_idx)):
            fin = np.isfinite(arr)
            if fin.ndim == 2:
                fin = fin.all(axis=1)
            if not fin.all():
                raise bad(field, _first_bad_foothold(~fin, starts), "contains NaN or inf")
    badr = np.abs(_row_norms(A_all) - 1.0) > _UNIT_TOL
    if badr.any():
        raise bad("A", _first_bad_foothold(badr, a_idx), "rows must have unit norm")
    # Twice the signed xy area per polygon: sum x_i y_{i+1} - sum x_{i+1} y_i, where the
    # next of a polygon's last vertex is its first.
    nxt = np.arange(1, len(V_all) + 1)
    nxt[v_start[1:] - 1] = v_start[:-1]
    x, y = V_all[:, 0], V_all[:, 1]
    s1 = np.add.reduceat(x * y[nxt], v_start[:-1])
    s2 = np.add.reduceat(x[nxt] * y, v_start[:-1])
    # Surely positive where it exceeds the rounding guard; elsewhere (near zero, negative,
    # non-finite) the constructor's formula decides.
    sure = (s1 - s2) > 1e-9 * (np.abs(s1) + np.abs(s2))
    for j in np.flatnonzero(~sure):
        xs, ys = x[v_start[j]:v_start[j + 1]], y[v_start[j]:v_start[j + 1]]
        nx = _NEXT_INDEX[k_rows[j]]
        exact = float(np.dot(xs, ys[nx]) - np.dot(xs[nx], ys))  # the constructor's formula
        if not exact > 0.0:
            raise bad("vertices", int(j), "must be counter-clockwise with positive area")
    out = []
    new = object.__new__
    for i in range(F):
        f = new(ConvexFoothold)
        a0, a1, v0, v1 = a_idx[i], a_idx[i + 1], v_idx[i], v_idx[i + 1]
        f.__dict__.update(normal=normals[i], offset=offsets[i], A=A_all[a0:a1],
                          c=c_all[a0:a1], vertices=V_all[v0:v1], foothold_id=ids[i],
                          area_m2=areas[i])
        out.append(f)
    return tuple(out)


_FS_KEYS = frozenset({"footholds", "map_stamp_ns", "drift_offset_m", "drift_sigma_m",
                      "source_age_s", "stage_latency_s"})


def _dec_foothold_set(h: Header, body: Any) -> FootholdSet:
    m = _expect_map("FootholdSet", body, _FS_KEYS)
    fl = m["footholds"]
    if not isinstance(fl, list):
        raise _fail("FootholdSet.footholds", f"expected a list, got {type(fl).__name__}")
    if len(fl) > FootholdSet.MAX_FOOTHOLDS:
        raise _fail("FootholdSet.footholds",
                    f"{len(fl)} footholds exceed the cap of {FootholdSet.MAX_FOOTHOLDS}")
    return FootholdSet(
        header=h,
        footholds=_dec_footholds(fl),
        map_stamp_ns=_int("FootholdSet.map_stamp_ns", m["map_stamp_ns"], 0, 2**63 - 1),
        drift_offset_m=_float("FootholdSet.drift_offset_m", m["drift_offset_m"]),
        drift_sigma_m=_float("FootholdSet.drift_sigma_m", m["drift_sigma_m"]),
        source_age_s=_float("FootholdSet.source_age_s", m["source_age_s"]),
        stage_latency_s=_str_num_map("FootholdSet.stage_latency_s", m["stage_latency_s"], float),
    )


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


def _dec_request(h: Header, body: Any) -> Request:
    m = _expect_map("Request", body, frozenset({"kind"}))
    return Request(header=h, kind=_str("Request.kind", m["kind"], 32))  # type: ignore[arg-type]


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
                    ) -> None:
    """Find the type before parsing and apply its byte cap (and ``expect``).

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
    _check_type_cap(data, expect)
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
        # Hostile magnitudes (1e300 in a pose) overflow in the invariant checks; the
        # result (inf / NaN) is rejected by them, so the warning itself is noise.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
            return _decode_frame(frame, len(data), expect)
    except DecodeError:
        raise
    except MessageError as exc:
        raise DecodeError(f"invalid content: {exc}") from None
    except Exception as exc:  # a defect of this decoder; still never escapes as another type
        log.error("decoder defect on a %d-byte frame: %r", len(data), exc)
        raise DecodeError(f"internal decoder error: {type(exc).__name__}: {exc}") from None


def _decode_frame(frame: Any, n_bytes: int, expect: Collection[str] | None) -> Message:
    if not isinstance(frame, list) or len(frame) != 5:
        raise DecodeError("frame: expected a msgpack array [type, seq, stamp_ns, frame_id, body]")
    name = _str("frame.type", frame[0], _MAX_TYPE_CHARS)
    dec = _DECODERS.get(name)
    if dec is None:
        raise DecodeError(f"frame: unknown message type {name!r}; valid: {sorted(_DECODERS)}")
    if expect is not None and name not in expect:
        raise DecodeError(f"frame: unexpected message type {name!r} here; accepted: "
                          f"{sorted(expect)}")
    if n_bytes > MAX_BYTES_BY_TYPE[name]:
        raise DecodeError(f"frame: {n_bytes} bytes exceed the {name} cap of "
                          f"{MAX_BYTES_BY_TYPE[name]} bytes")
    header = Header(
        seq=_int("header.seq", frame[1], 0, 2**63 - 1),
        stamp_ns=_int("header.stamp_ns", frame[2], 0, 2**63 - 1),
        frame_id=_str("header.frame_id", frame[3], 128),
    )
    return dec(header, frame[4])  # type: ignore[no-any-return]
