"""Bytes-level tests of the codec: round trips, the spec's layout, every class of bad input.

Frames are also built by hand here, from ``PROTOCOL.md`` alone (``_frame``),
so the tests check the written spec, not only that encode and decode agree.
"""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from foothold_api import codec
from foothold_api.errors import DecodeError, MessageError
from foothold_api.messages import (
    MESSAGE_TYPES,
    ConvexFoothold,
    ErrorReply,
    FootholdSet,
    Header,
    PointCloudFrame,
    Request,
    RobotState,
    ServiceStatus,
)

#: Magic and version of PROTOCOL.md (version 2), written out: the spec, not the code's constant.
PREAMBLE = b"FH\x02\x00"

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# ----------------------------------------------------------------------------- strategies

u63 = st.integers(0, 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
small = st.floats(-100.0, 100.0, allow_nan=False)
short_text = st.text(max_size=64)
headers = st.builds(Header, seq=u63, stamp_ns=u63, frame_id=st.text(max_size=128))


@st.composite
def footholds(draw: st.DrawFn) -> ConvexFoothold:
    k = draw(st.integers(3, 64))
    jitter = np.array(draw(st.lists(st.floats(0.0, 0.45), min_size=k, max_size=k)))
    ang = (np.arange(k) + jitter) * (2 * np.pi / k)
    r = draw(st.floats(0.01, 2.0))
    cx, cy = draw(small), draw(small)
    xy = np.column_stack([cx + r * np.cos(ang), cy + r * np.sin(ang)])
    nx, ny = draw(st.floats(-1, 1)), draw(st.floats(-1, 1))
    nz = draw(st.floats(0.2, 1.0))
    return ConvexFoothold.from_polygon(xy, (nx, ny, nz), draw(small), foothold_id=draw(u63))


latency_maps = st.dictionaries(short_text, finite, max_size=8)


@st.composite
def foothold_sets(draw: st.DrawFn) -> FootholdSet:
    return FootholdSet(
        header=draw(headers),
        footholds=tuple(draw(st.lists(footholds(), max_size=6))),
        map_stamp_ns=draw(u63),
        drift_offset_m=draw(finite),
        drift_sigma_m=draw(st.floats(0, 1e6)),
        source_age_s=draw(st.floats(0, 1e6)),
        stage_latency_s=draw(latency_maps),
    )


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = draw(st.lists(small, min_size=3, max_size=3))
    return T


robot_states = st.builds(
    RobotState, header=headers, base_pose=poses(),
    base_twist=st.lists(small, min_size=6, max_size=6).map(np.array),
    left_foot_pose=poses(), right_foot_pose=poses(),
    stance=st.sampled_from(["left", "right"]), left_contact=st.booleans(),
    right_contact=st.booleans(),
)


@st.composite
def point_clouds(draw: st.DrawFn) -> PointCloudFrame:
    rows, cols = draw(st.integers(0, 6)), draw(st.integers(1, 7))
    vals = st.one_of(st.floats(-50, 50, width=32), st.just(float("nan")))
    pts = np.array(draw(st.lists(vals, min_size=3 * rows * cols, max_size=3 * rows * cols)),
                   dtype=np.float32).reshape(rows * cols, 3)
    shape = (rows, cols) if rows and draw(st.booleans()) else None
    return PointCloudFrame(header=draw(headers), points=pts, sensor_pose=draw(poses()),
                           image_shape=shape)


statuses = st.builds(
    ServiceStatus, header=headers, state=short_text, uptime_s=finite,
    counters=st.dictionaries(short_text, st.integers(-(2**63), 2**63 - 1), max_size=8),
    stage_latency_ms=latency_maps, drift_offset_m=finite, drift_sigma_m=finite,
    last_foothold_seq=st.integers(-1, 2**63 - 1),
)
errors = st.builds(ErrorReply, header=headers, code=st.text(min_size=1, max_size=64),
                   reason=st.text(max_size=4096))
requests = st.builds(Request, header=headers,
                     kind=st.sampled_from(["status", "latest_footholds", "reset"]))

ALL = {
    "FootholdSet": foothold_sets(), "RobotState": robot_states, "PointCloudFrame": point_clouds(),
    "ServiceStatus": statuses, "ErrorReply": errors, "Request": requests,
}


def test_strategies_cover_every_message_type() -> None:
    assert set(ALL) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(ALL))
def test_round_trip_is_exact_and_canonical(name: str) -> None:
    @SETTINGS
    @given(ALL[name])
    def check(msg: object) -> None:
        data = codec.encode(msg)  # type: ignore[arg-type]
        assert data[:4] == PREAMBLE
        back = codec.decode(data)
        assert type(back) is type(msg)
        assert back == msg
        assert codec.encode(back) == data  # one encoding per message
        assert len(data) <= codec.MAX_BYTES_BY_TYPE[name]

    check()


def test_decoded_objects_are_assembled_with_every_field_of_their_class() -> None:
    """The decoder builds some objects without their constructors: none may miss a field."""
    import dataclasses

    fs = FootholdSet(Header(seq=2), (ConvexFoothold.from_polygon(
        [[0, 0], [1, 0], [0, 1]], (0, 0, 1), 0.1, 3),), stage_latency_s={"a": 0.5})
    back = codec.decode(codec.encode(fs))
    req = codec.decode(codec.encode(Request(Header(seq=4), kind="reset")))
    assert isinstance(back, FootholdSet) and isinstance(req, Request)
    for obj in (back, back.header, back.footholds[0], req, req.header):
        names = [f.name for f in dataclasses.fields(obj)]  # type: ignore[arg-type]
        assert list(vars(obj)) == names, type(obj).__name__
    assert back == fs and req == Request(Header(seq=4), kind="reset")
    with pytest.raises(dataclasses.FrozenInstanceError):
        back.map_stamp_ns = 1  # type: ignore[misc]
    for bad in ({"drift_sigma_m": -1.0}, {"source_age_s": -0.5}):
        check_rejected(_frame("FootholdSet", _set_body([_square()], **bad)), "must be >= 0")


# ----------------------------------------------------------------------------- spec by hand


def _arr(a: np.ndarray, dtype: str) -> dict[str, object]:
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _frame(name: str, body: object, seq: int = 3, stamp: int = 44, frame_id: str = "odom",
           version: int = 2) -> bytes:
    """A frame written from PROTOCOL.md section 2, independently of the codec."""
    return (b"FH" + struct.pack("<H", version)
            + msgpack.packb([name, seq, stamp, frame_id, body], use_bin_type=True))


def _pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _robot_body(**over: object) -> dict[str, object]:
    body: dict[str, object] = {
        "base_pose": _arr(_pose(1.0, 2.0, 0.85), "<f8"),
        "base_twist": _arr(np.array([0.5, 0, 0, 0, 0, 0.1]), "<f8"),
        "left_foot_pose": _arr(_pose(1.0, 2.15, 0.0), "<f8"),
        "right_foot_pose": _arr(_pose(1.2, 1.85, 0.0), "<f8"),
        "stance": "right",
        "left_contact": False,
        "right_contact": True,
    }
    body.update(over)
    return body


def _square(**over: object) -> dict[str, object]:
    """One foothold's fields (PROTOCOL.md section 3 names), a unit square at z = 0.3."""
    f: dict[str, object] = {
        "id": 9, "normal": np.array([0, 0, 1.0]), "offset": 0.3,
        "A": np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float), "c": np.array([0, 1, 1, 0.0]),
        "vertices": np.array([[0, 0, 0.3], [1, 0, 0.3], [1, 1, 0.3], [0, 1, 0.3]], float),
        "area_m2": 1.0,
    }
    f.update(over)
    return f


def _table(fhs: list[dict[str, object]], **over: object) -> dict[str, object]:
    """The packed foothold table of PROTOCOL.md section 3, written from the spec.

    One array per field for the whole set: per-foothold fields stacked, rows of
    A, c and vertices concatenated in foothold order, counts in
    ``n_halfspaces`` / ``n_vertices``. ``over`` replaces whole columns.
    """
    def col(key: str) -> list[np.ndarray]:
        return [np.asarray(f[key], dtype=float) for f in fhs]

    def stack(parts: list[np.ndarray], width: int | None) -> np.ndarray:
        if parts:
            return np.concatenate(parts)
        return np.zeros((0,) if width is None else (0, width))

    t: dict[str, object] = {
        "id": _arr(np.array([f["id"] for f in fhs], dtype=np.uint64).reshape(len(fhs)), "<u8"),
        "n_halfspaces": _arr(np.array([len(a) for a in col("A")], dtype=np.uint8), "<u1"),
        "n_vertices": _arr(np.array([len(v) for v in col("vertices")], dtype=np.uint8), "<u1"),
        "normal": _arr(np.array(col("normal")).reshape(len(fhs), 3), "<f8"),
        "offset": _arr(np.array([f["offset"] for f in fhs], dtype=float), "<f8"),
        "area_m2": _arr(np.array([f["area_m2"] for f in fhs], dtype=float), "<f8"),
        "A": _arr(stack(col("A"), 2), "<f8"),
        "c": _arr(stack(col("c"), None), "<f8"),
        "vertices": _arr(stack(col("vertices"), 3), "<f8"),
    }
    t.update(over)
    return t


def _set_body(fhs: list[dict[str, object]], table: dict[str, object] | None = None,
              **over: object) -> dict[str, object]:
    body: dict[str, object] = {"footholds": _table(fhs) if table is None else table,
                               "map_stamp_ns": 12, "drift_offset_m": 0.0,
                               "drift_sigma_m": 0.0, "source_age_s": 0.01,
                               "stage_latency_s": {"crop": 0.001}}
    body.update(over)
    return body


def test_hand_written_robot_state_frame_decodes_to_the_expected_object() -> None:
    msg = codec.decode(_frame("RobotState", _robot_body()))
    assert isinstance(msg, RobotState)
    assert msg.header == Header(seq=3, stamp_ns=44, frame_id="odom")
    assert msg.base_pose[:3, 3].tolist() == [1.0, 2.0, 0.85]
    assert msg.base_twist.tolist() == [0.5, 0, 0, 0, 0, 0.1]
    assert msg.stance == "right" and msg.left_contact is False and msg.right_contact is True
    # And the codec writes exactly those bytes.
    assert codec.encode(msg) == _frame("RobotState", _robot_body())


def test_hand_written_foothold_set_frame_decodes_to_the_expected_geometry() -> None:
    msg = codec.decode(_frame("FootholdSet", _set_body([_square()])))
    assert isinstance(msg, FootholdSet)
    (f,) = msg.footholds
    ref = ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0, 1), 0.3, 9)
    assert f == ref
    assert msg.stage_latency_s == {"crop": 0.001} and msg.map_stamp_ns == 12
    assert codec.encode(msg) == _frame("FootholdSet", _set_body([_square()]))


def test_hand_written_table_of_mixed_polygons_splits_rows_by_the_counts() -> None:
    tri = ConvexFoothold.from_polygon([[2, 0], [3, 0], [2, 1]], (0.1, 0, 1), 0.2, 4)
    hexa = ConvexFoothold.from_polygon(
        [[np.cos(a), np.sin(a)] for a in np.arange(6) * np.pi / 3], (0, 0.2, 1), -0.1, 2**63 - 1)
    fhs = [_fields(f) for f in (tri, hexa, tri)]
    data = _frame("FootholdSet", _set_body(fhs))
    msg = codec.decode(data)
    assert isinstance(msg, FootholdSet) and list(msg.footholds) == [tri, hexa, tri]
    assert [len(f.vertices) for f in msg.footholds] == [3, 6, 3]
    assert codec.encode(msg) == data
    # The empty set: every column has zero rows.
    empty = codec.decode(_frame("FootholdSet", _set_body([])))
    assert isinstance(empty, FootholdSet) and empty.footholds == ()
    assert codec.encode(empty) == _frame("FootholdSet", _set_body([]))


def test_foothold_set_bytes_follow_the_spec_layout() -> None:
    """The packed table's bytes, read back with msgpack alone (PROTOCOL.md section 3)."""
    fs = FootholdSet(Header(seq=1), (
        ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0, 1), 0.3, 9),
        ConvexFoothold.from_polygon([[2, 0], [3, 0], [2, 1]], (0, 0, 1), 0.0, 5)))
    data = codec.encode(fs)
    assert data[:4] == PREAMBLE
    name, seq, stamp, frame_id, body = msgpack.unpackb(data[4:], raw=False)
    assert (name, seq, stamp, frame_id) == ("FootholdSet", 1, 0, "odom")
    t = body["footholds"]
    assert set(t) == {"id", "n_halfspaces", "n_vertices", "normal", "offset", "area_m2", "A",
                      "c", "vertices"}
    assert t["id"] == {"dtype": "<u8", "shape": [2], "data": struct.pack("<2Q", 9, 5)}
    assert t["n_halfspaces"] == {"dtype": "<u1", "shape": [2], "data": bytes([4, 3])}
    assert t["n_vertices"] == {"dtype": "<u1", "shape": [2], "data": bytes([4, 3])}
    assert t["offset"]["data"] == struct.pack("<2d", 0.3, 0.0)
    assert t["area_m2"]["data"] == struct.pack("<2d", 1.0, 0.5)
    assert t["A"]["shape"] == [7, 2] and t["c"]["shape"] == [7] and t["vertices"]["shape"] == [7, 3]
    rows = np.frombuffer(t["vertices"]["data"], "<f8").reshape(7, 3)
    np.testing.assert_array_equal(rows[4:], fs.footholds[1].vertices)


def test_encoding_does_not_depend_on_array_layout_or_dtype() -> None:
    """The copy-free encoder path and the converting one write the same bytes."""
    f = ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0.1, 1), 0.2, 3)
    ref = codec.encode(FootholdSet(Header(), (f, f)))
    odd = object.__new__(ConvexFoothold)
    odd.__dict__.update(f.__dict__)
    odd.__dict__["A"] = np.asfortranarray(f.A)  # not C-contiguous
    odd.__dict__["vertices"] = f.vertices.astype(">f8")  # big-endian
    odd.__dict__["c"] = np.repeat(f.c, 2)[::2]  # a strided view
    assert codec.encode(FootholdSet(Header(), (f, odd))) == ref


# ----------------------------------------------------------------------------- rejections


def check_rejected(data: object, *words: str) -> str:
    with pytest.raises(DecodeError) as info:
        codec.decode(data)  # type: ignore[arg-type]
    reason = str(info.value)
    for w in words:
        assert w in reason, reason
    return reason


@pytest.mark.parametrize("data", [b"", b"F", PREAMBLE, PREAMBLE + b"\xc1", b"\x00" * 50,
                                  PREAMBLE + b"\x95\xa7Request", "not bytes", None, 12])
def test_malformed_frames_are_rejected(data: object) -> None:
    check_rejected(data)


def test_every_truncation_of_every_type_is_rejected() -> None:
    rng = np.random.default_rng(1)
    fs = FootholdSet(Header(), tuple(
        ConvexFoothold.from_polygon(rng.uniform(-1, 1, (2,)) + np.array(
            [[0, 0], [0.2, 0], [0.2, 0.2], [0, 0.2]]), (0, 0, 1), 0.1, i) for i in range(3)))
    msgs = [fs, codec.decode(_frame("RobotState", _robot_body())),
            PointCloudFrame(Header(), rng.normal(size=(5, 3)), np.eye(4)),
            ServiceStatus(Header(), counters={"a": 1}), ErrorReply(Header(), code="x"),
            Request(Header(), kind="reset")]
    for m in msgs:
        data = codec.encode(m)
        for n in range(len(data)):
            check_rejected(data[:n])


def test_wrong_version_and_magic_are_rejected() -> None:
    assert codec.PROTOCOL_VERSION == 2
    good = codec.encode(Request(Header()))
    check_rejected(b"FH\x03\x00" + good[4:], "unsupported protocol version 3")
    check_rejected(b"FH\x00\x02" + good[4:], "unsupported protocol version 512")
    check_rejected(b"HF" + good[2:], "bad magic")
    # The hand-built frame with a future version too.
    check_rejected(_frame("RobotState", _robot_body(), version=3), "version")


def test_version_1_frames_are_rejected_not_misread() -> None:
    """PROTOCOL.md section 6: a receiver accepts only its own version; v1 is not decoded."""
    v1_set = {"footholds": [{"id": 9, "normal": _arr(np.array([0, 0, 1.0]), "<f8"),
                             "offset": 0.3, "A": _arr(np.asarray(_square()["A"]), "<f8"),
                             "c": _arr(np.asarray(_square()["c"]), "<f8"),
                             "vertices": _arr(np.asarray(_square()["vertices"]), "<f8"),
                             "area_m2": 1.0}],
              "map_stamp_ns": 12, "drift_offset_m": 0.0, "drift_sigma_m": 0.0,
              "source_age_s": 0.01, "stage_latency_s": {}}
    for data in (_frame("FootholdSet", v1_set, version=1),
                 _frame("Request", {"kind": "status"}, version=1)):
        check_rejected(data, "unsupported protocol version 1, this side speaks 2")
    # A v1 foothold list under the v2 version number is a malformed v2 body, not a set.
    check_rejected(_frame("FootholdSet", v1_set), "FootholdSet.footholds", "expected a map")


def test_oversized_frames_are_rejected_before_parsing_and_per_type() -> None:
    check_rejected(PREAMBLE + b"\x00" * codec.MAX_MESSAGE_BYTES, "exceed the cap")
    # A Request frame is tiny; 3 kB of it is over the Request cap even if well formed.
    check_rejected(_frame("Request", {"kind": "s" * 3000}), "Request cap")
    # The type's cap applies before the body is parsed.
    check_rejected(PREAMBLE + b"\x95\xabFootholdSet" + b"\xc0" * (3 * 1024 * 1024),
                   "FootholdSet cap")
    # Only the canonical one-byte array header and fixstr type let a decoder find the type.
    check_rejected(PREAMBLE + b"\xdc\x00\x05\xa7Request", "fixarray")
    check_rejected(PREAMBLE + b"\x95\xd9\x07Request", "fixstr")
    # A tighter cap from the caller.
    data = codec.encode(Request(Header()))
    with pytest.raises(DecodeError, match="exceed the cap"):
        codec.decode(data, max_bytes=len(data) - 1)


def test_caps_on_counts_and_strings() -> None:
    sq = _square()
    check_rejected(_frame("FootholdSet", _set_body([sq] * 257)), "footholds.id.shape[0]", "256")
    full = codec.decode(_frame("FootholdSet", _set_body([sq] * 256)))  # 256 is allowed
    assert isinstance(full, FootholdSet) and len(full.footholds) == 256
    big = np.zeros((16385, 3))
    check_rejected(_frame("FootholdSet", _set_body([sq], _table([sq], vertices=_arr(big, "<f8")))),
                   "footholds.vertices.shape[0]")
    ring = np.column_stack([np.cos(np.arange(65) / 65 * 2 * np.pi),
                            np.sin(np.arange(65) / 65 * 2 * np.pi)])
    big_polygon = ConvexFoothold.from_polygon(ring[:64], (0, 0, 1), 0.0)
    fh = {"id": 1, "normal": big_polygon.normal, "offset": 0.0, "A": big_polygon.A,
          "c": big_polygon.c, "vertices": big_polygon.vertices, "area_m2": big_polygon.area_m2}
    assert isinstance(codec.decode(_frame("FootholdSet", _set_body([fh]))), FootholdSet)
    fh65 = dict(fh, vertices=np.column_stack([ring, np.zeros(65)]))
    check_rejected(_frame("FootholdSet", _set_body([fh65])), "footholds[0].vertices",
                   "need 3..64 vertices, got 65")
    huge = {"dtype": "<f4", "shape": [4_000_001, 3], "data": b""}
    check_rejected(_frame("PointCloudFrame", {"points": huge, "sensor_pose": _arr(np.eye(4), "<f8"),
                                        "image_shape": None}), "points.shape[0]")
    check_rejected(_frame("RobotState", _robot_body(), frame_id="f" * 129), "frame_id")
    check_rejected(_frame("ErrorReply", {"code": "c", "reason": "r" * 4097}), "reason")
    check_rejected(_frame("ServiceStatus", {
        "state": "running", "uptime_s": 0.0, "counters": {f"k{i}": i for i in range(65)},
        "stage_latency_ms": {}, "drift_offset_m": 0.0, "drift_sigma_m": 0.0,
        "last_foothold_seq": -1}), "counters")


def test_deep_nesting_is_rejected() -> None:
    check_rejected(PREAMBLE + b"\x91" * 100_000 + b"\xc0", "fixarray")
    # Behind a valid start (a type whose cap allows 100 kB), the parser's depth limit acts.
    head = PREAMBLE + b"\x95\xafPointCloudFrame\x00\x00\xa4odom"
    check_rejected(head + b"\x91" * 100_000 + b"\xc0", "malformed msgpack")
    check_rejected(_frame("Request", {"kind": [[[[[["status"]]]]]]}), "Request.kind")


@pytest.mark.parametrize("bad, words", [
    (_robot_body(base_twist=_arr(np.array([np.nan, 0, 0, 0, 0, 0]), "<f8")), ["NaN"]),
    (_robot_body(base_twist=_arr(np.array([np.inf, 0, 0, 0, 0, 0]), "<f8")), ["NaN or inf"]),
    (_robot_body(base_pose=_arr(_pose(np.nan, 0, 0), "<f8")), ["base_pose"]),
])
def test_nan_and_inf_are_rejected(bad: dict[str, object], words: list[str]) -> None:
    check_rejected(_frame("RobotState", bad), *words)


def test_nan_in_float_fields_and_footholds_is_rejected_but_allowed_in_point_pixels() -> None:
    sq = _square()
    check_rejected(_frame("FootholdSet", _set_body([sq], drift_offset_m=float("nan"))), "finite")
    check_rejected(_frame("FootholdSet", _set_body([sq], stage_latency_s={"a": float("inf")})),
             "finite")
    V = np.array([[0, 0, np.nan], [1, 0, 0.3], [1, 1, 0.3], [0, 1, 0.3]])
    check_rejected(_frame("FootholdSet", _set_body([sq, _square(vertices=V)])),
                   "footholds[1].vertices", "NaN")
    check_rejected(_frame("FootholdSet", _set_body([sq, _square(offset=float("nan"))])),
                   "footholds[1].offset", "finite")
    check_rejected(_frame("FootholdSet", _set_body([_square(area_m2=float("inf")), sq])),
                   "footholds[0].area_m2", "finite")
    pts = np.array([[np.nan, 0, 0], [1, 2, 3]], np.float32)
    body = {"points": _arr(pts, "<f4"), "sensor_pose": _arr(np.eye(4), "<f8"),
            "image_shape": [1, 2]}
    msg = codec.decode(_frame("PointCloudFrame", body))
    assert isinstance(msg, PointCloudFrame) and math.isnan(msg.points[0, 0])
    pts[0, 0] = np.inf
    body["points"] = _arr(pts, "<f4")
    check_rejected(_frame("PointCloudFrame", body), "inf")


@pytest.mark.parametrize("over, words", [
    ({"base_pose": _arr(np.eye(4), "<f4")}, ["dtype must be '<f8'"]),
    ({"base_pose": _arr(np.eye(4), ">f8")}, ["dtype"]),
    ({"base_pose": {"dtype": "<f8", "shape": [4, 4], "data": b"\x00" * 120}}, ["needs 128"]),
    ({"base_pose": {"dtype": "<f8", "shape": [16], "data": b"\x00" * 128}}, ["dimensions"]),
    ({"base_pose": {"dtype": "<f8", "shape": [4, 4], "data": "text"}}, ["binary"]),
    ({"base_pose": {"dtype": "<f8", "shape": [4, 4]}}, ["missing ['data']"]),
    ({"base_twist": _arr(np.zeros(5), "<f8")}, ["shape[0] must be 6"]),
    ({"stance": "middle"}, ["stance"]),
    ({"left_contact": 1}, ["bool"]),
    ({"extra": 1}, ["unexpected"]),
    ({"base_pose": _arr(np.diag([2.0, 1, 1, 1]), "<f8")}, ["orthonormal"]),
])
def test_wrong_fields_are_rejected_with_a_reason(over: dict[str, object], words: list[str]
                                                 ) -> None:
    check_rejected(_frame("RobotState", _robot_body(**over)), *words)


def test_missing_keys_types_and_header_fields_are_rejected() -> None:
    body = _robot_body()
    del body["stance"]
    check_rejected(_frame("RobotState", body), "missing ['stance']")
    check_rejected(_frame("Telemetry", {}), "unknown message type")
    check_rejected(_frame("RobotState", _robot_body(), seq=-1), "header.seq")
    check_rejected(_frame("RobotState", _robot_body(), seq=True), "header.seq")  # type: ignore[arg-type]
    check_rejected(_frame("RobotState", _robot_body(), stamp=2**63), "header.stamp_ns")
    check_rejected(_frame("Request", {"kind": "shutdown"}), "Request.kind")
    sq = _square()
    for key, dtype in (("offset", "<f4"), ("id", "<i8"), ("n_vertices", "<u2")):
        bad = _table([sq])
        bad[key] = dict(bad[key], dtype=dtype)  # type: ignore[arg-type]
        check_rejected(_frame("FootholdSet", _set_body([sq], bad)), f"footholds.{key}",
                       "dtype must be")
    bad = _table([sq])
    del bad["c"]
    check_rejected(_frame("FootholdSet", _set_body([sq], bad)), "missing ['c']")
    check_rejected(_frame("FootholdSet", _set_body([sq], dict(_table([sq]), extra=1))),
                   "unexpected")
    data = PREAMBLE + msgpack.packb(["Request", 0, 0, "odom", {"kind": msgpack.ExtType(
        1, b"x")}], use_bin_type=True)
    check_rejected(data, "ext")
    with pytest.raises(DecodeError, match="unexpected message type"):
        codec.decode(codec.encode(Request(Header())), expect=("RobotState",))


def test_invalid_geometry_is_rejected() -> None:
    cw = np.array([[0, 0, 0.3], [0, 1, 0.3], [1, 1, 0.3], [1, 0, 0.3]], float)
    for over, word in [
        ({"vertices": cw}, "footholds[1].vertices: must be counter-clockwise"),
        ({"normal": np.array([0, 0, 2.0])}, "footholds[1].normal: must be a unit"),
        ({"normal": np.array([0, 0, -1.0])}, "positive z"),
        ({"A": np.array([[0, -2], [1, 0], [0, 1], [-1, 0]], float)}, "footholds[1].A: rows"),
        ({"A": np.array([[0, -1], [1, 0]], float), "c": np.zeros(2)},
         "footholds[1].A: need 3..64 half-spaces, got 2"),
        ({"vertices": cw[:2]}, "footholds[1].vertices: need 3..64 vertices, got 2"),
        ({"id": 2**63}, "footholds[1].id"),
    ]:
        check_rejected(_frame("FootholdSet", _set_body([_square(), _square(**over)])), word)
    # Columns that do not add up to the counts name the column.
    sq = _square()
    t = _table([sq, sq], c=_arr(np.zeros(7), "<f8"))
    check_rejected(_frame("FootholdSet", _set_body([sq, sq], t)),
                   "footholds.c: has 7 rows, n_halfspaces sum to 8")
    t = _table([sq, sq], normal=_arr(np.tile([0, 0, 1.0], (3, 1)), "<f8"))
    check_rejected(_frame("FootholdSet", _set_body([sq, sq], t)),
                   "footholds.normal: has 3 rows, id has 2")


def test_encode_refuses_non_messages() -> None:
    with pytest.raises(MessageError, match="not a protocol message"):
        codec.encode(Header())  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- fast path


_MUTATIONS = ["none", "scale_normal", "flip_normal", "reverse", "nan", "inf", "row_scale",
              "drop_row", "drop_c", "collinear", "tiny_normal_error", "few_vertices", "big_id",
              "offset_nan", "area_inf"]


def _fields(f: ConvexFoothold) -> dict[str, object]:
    return {"id": f.foothold_id, "normal": f.normal, "offset": f.offset, "A": f.A, "c": f.c,
            "vertices": f.vertices, "area_m2": f.area_m2}


@SETTINGS
@given(footholds(), st.sampled_from(_MUTATIONS), st.integers(0, 2**32 - 1))
def test_foothold_decoding_accepts_exactly_what_the_constructor_accepts(
    f: ConvexFoothold, mutation: str, seed: int
) -> None:
    """codec's batched validation mirrors ConvexFoothold.__post_init__ (see codec)."""
    rng = np.random.default_rng(seed)
    n, A, c, V = f.normal.copy(), f.A.copy(), f.c.copy(), f.vertices.copy()
    offset, fid, area = f.offset, f.foothold_id, f.area_m2
    i = int(rng.integers(len(V)))
    if mutation == "scale_normal":
        n = n * (1 + rng.choice([1e-7, 5e-7, 2e-6, 1e-3]) * rng.choice([-1, 1]))
    elif mutation == "flip_normal":
        n[2] = -n[2]
    elif mutation == "reverse":
        V = V[::-1].copy()
    elif mutation == "nan":
        [A, c, V][int(rng.integers(3))].flat[0] = np.nan
    elif mutation == "inf":
        V[i, 0] = np.inf
    elif mutation == "row_scale":
        A[i % len(A)] *= 1 + rng.choice([5e-7, 3e-6])
    elif mutation == "drop_row":
        A, c = A[1:], c[1:]
    elif mutation == "drop_c":
        c = c[1:]
    elif mutation == "collinear":
        V[:, 1] = V[:, 0] * 0.5
    elif mutation == "tiny_normal_error":
        n[0] += 1e-6
    elif mutation == "few_vertices":
        V = V[:2]
    elif mutation == "big_id":
        fid = 2**63 - 1
    elif mutation == "offset_nan":
        offset = math.nan
    elif mutation == "area_inf":
        area = -math.inf
    body = {"id": fid, "normal": n, "offset": offset, "A": A, "c": c, "vertices": V,
            "area_m2": area}
    try:
        ref = ConvexFoothold(normal=n, offset=offset, A=A, c=c, vertices=V, foothold_id=fid,
                             area_m2=area)
    except MessageError:
        ref = None
    # The mutated foothold sits among valid ones (the codec validates a set in one batch).
    others = [_square(id=j) for j in range(int(rng.integers(0, 4)))]
    pos = int(rng.integers(0, len(others) + 1))
    bodies = others[:pos] + [body] + others[pos:]
    try:
        got = codec.decode(_frame("FootholdSet", _set_body(bodies)))
    except DecodeError as exc:
        assert ref is None, f"codec rejected what the constructor accepts: {exc}"
        assert "internal" not in str(exc)
        if mutation == "drop_c":  # one count for A and c: the c column no longer adds up
            assert "footholds.c: has" in str(exc), exc
        else:
            assert f"footholds[{pos}]" in str(exc), exc
    else:
        assert ref is not None, f"codec accepted what the constructor rejects ({mutation})"
        assert isinstance(got, FootholdSet) and got.footholds[pos] == ref
        assert len(got.footholds) == len(bodies)
        assert not got.footholds[pos].vertices.flags.writeable


@pytest.mark.parametrize("which", ["normal", "A"])
def test_unit_norm_tolerance_edge_is_decided_as_the_constructor_decides(which: str) -> None:
    """Norms a few ulp either side of 1 +- 1e-6: the batched check defers to the exact one."""
    sq = ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0.6, 0.8), 0.3, 1)
    base = sq.normal if which == "normal" else sq.A[0]
    outcomes = set()
    for sign in (-1.0, 1.0):
        target = 1.0 + sign * 1e-6
        scale = target / np.linalg.norm(base)
        for ulps in range(-40, 41, 4):
            s = scale
            for _ in range(abs(ulps)):
                s = np.nextafter(s, np.inf if ulps > 0 else -np.inf)
            vec = base * s
            fields = _fields(sq)
            if which == "normal":
                fields["normal"] = vec
            else:
                A = sq.A.copy()
                A[0] = vec
                fields["A"] = A
            try:
                ConvexFoothold(normal=fields["normal"], offset=sq.offset, A=fields["A"], c=sq.c,
                               vertices=sq.vertices, foothold_id=1, area_m2=sq.area_m2)
                ok = True
            except MessageError:
                ok = False
            outcomes.add(ok)
            data = _frame("FootholdSet", _set_body([_square(), fields]))
            if ok:
                assert isinstance(codec.decode(data), FootholdSet)
            else:
                check_rejected(data, f"footholds[1].{which}")
    assert outcomes == {True, False}  # the sweep straddles the tolerance


@SETTINGS
@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(0, 2 * np.pi),
       st.floats(1e-3, 10.0), st.floats(-30.0, -2.0), st.booleans())
def test_sliver_polygons_far_from_the_origin_are_decided_as_the_constructor_decides(
    cx: float, cy: float, angle: float, length: float, log_width: float, flip: bool
) -> None:
    """Areas at the rounding limit of the coordinates: the batched bound defers to the exact."""
    u = np.array([np.cos(angle), np.sin(angle)])
    w = np.array([-u[1], u[0]]) * length * 10.0**log_width
    xy = np.array([cx, cy]) + np.array([[0, 0], length * u, length * u / 2 + w])
    if flip:
        xy = xy[::-1]
    fh = ConvexFoothold.from_polygon([[0, 0], [1, 0], [0, 1]], (0, 0, 1), 0.0, 1)
    A, c = fh.A, fh.c  # valid unit rows; the area check looks at the vertices only
    V = np.column_stack([xy, np.zeros(3)])
    try:
        ConvexFoothold(normal=fh.normal, offset=0.0, A=A, c=c, vertices=V, area_m2=0.0)
        ok = True
    except MessageError:
        ok = False
    fields = {"id": 1, "normal": fh.normal, "offset": 0.0, "A": A, "c": c, "vertices": V,
              "area_m2": 0.0}
    data = _frame("FootholdSet", _set_body([_square(), fields]))
    if ok:
        assert isinstance(codec.decode(data), FootholdSet)
    else:
        check_rejected(data, "footholds[1].vertices", "counter-clockwise")


_STRUCT_MUTATIONS = ["none", "dtype_f4", "dtype_list", "shape_bool", "shape_float",
                     "shape_extra_dim", "short_data", "data_str", "missing_key", "extra_key",
                     "array_extra_key", "array_missing_key", "rows", "too_many_rows", "not_a_map",
                     "column_not_a_map", "cols", "count_low", "count_high", "count_sum",
                     "shape_list_of_lists", "table_not_dict"]


def _mutate_table(t: dict[str, object], mutation: str, key: str, rng: np.random.Generator
                  ) -> object:
    """One structural corruption of a packed foothold table (or of its column ``key``)."""
    b: dict[str, object] = {k: dict(v) for k, v in t.items()}  # type: ignore[call-overload]
    arr = b[key]
    assert isinstance(arr, dict)
    shape = list(arr["shape"])
    if mutation == "dtype_f4":
        arr["dtype"] = "<f4"
    elif mutation == "dtype_list":
        arr["dtype"] = ["<f8"]  # unhashable
    elif mutation == "shape_bool":
        arr["shape"] = [True, *shape[1:]] if len(shape) == 1 else [shape[0], True]
    elif mutation == "shape_float":
        arr["shape"] = [float(shape[0]), *shape[1:]]
    elif mutation == "shape_extra_dim":
        arr["shape"] = [*shape, 1]
    elif mutation == "short_data":
        arr["data"] = arr["data"][:-1]  # type: ignore[index]
    elif mutation == "data_str":
        arr["data"] = "x" * len(arr["data"])  # type: ignore[arg-type]
    elif mutation == "missing_key":
        del b[key]
    elif mutation == "extra_key":
        b["extra"] = {"dtype": "<f8", "shape": [0], "data": b""}
    elif mutation == "array_extra_key":
        arr["order"] = "C"
    elif mutation == "array_missing_key":
        del arr[str(rng.choice(["dtype", "shape", "data"]))]
    elif mutation == "rows":  # one row fewer, data to match
        item = len(arr["data"]) // max(math.prod(shape), 1) if shape[0] else 1  # type: ignore
        per_row = item * math.prod(shape[1:])
        if shape[0]:
            arr["shape"] = [shape[0] - 1, *shape[1:]]
            arr["data"] = arr["data"][per_row:]  # type: ignore[index]
    elif mutation == "too_many_rows":
        n = 257 if key in ("id", "n_halfspaces", "n_vertices", "normal", "offset",
                           "area_m2") else 16385
        item = 1 if key.startswith("n_") else 8
        arr["shape"], arr["data"] = [n, *shape[1:]], bytes(item * n * math.prod(shape[1:]))
    elif mutation == "not_a_map":
        return [1, 2, 3]
    elif mutation == "table_not_dict":
        return list(b.values())
    elif mutation == "column_not_a_map":
        b[key] = [arr["dtype"], arr["shape"], arr["data"]]
    elif mutation == "cols" and len(shape) == 2:
        arr["shape"] = [shape[0] * shape[1], 1]
    elif mutation in ("count_low", "count_high", "count_sum"):
        ck = key if key.startswith("n_") else str(rng.choice(["n_halfspaces", "n_vertices"]))
        counts = bytearray(b[ck]["data"])  # type: ignore[index]
        j = int(rng.integers(len(counts)))
        counts[j] = {"count_low": 2, "count_high": 65}.get(mutation, counts[j] + 1)
        b[ck]["data"] = bytes(counts)  # type: ignore[index]
    elif mutation == "shape_list_of_lists":
        arr["shape"] = [[s] for s in shape]
    return b


_TABLE_KEYS = ["id", "n_halfspaces", "n_vertices", "normal", "offset", "area_m2", "A", "c",
               "vertices"]


@pytest.mark.parametrize("mutation", _STRUCT_MUTATIONS)
def test_fast_structure_check_accepts_exactly_what_the_checked_path_accepts(mutation: str
                                                                            ) -> None:
    """codec._columns_fast (C-level passes) vs codec._columns_checked (one column at a time).

    Every mutation on every column, for sets of 1 to 4 footholds of random sizes.
    """
    @settings(max_examples=8, deadline=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(st.lists(footholds(), min_size=1, max_size=4), st.integers(0, 2**32 - 1))
    def check(fs: list[ConvexFoothold], seed: int) -> None:
        rng = np.random.default_rng(seed)
        for key in _TABLE_KEYS:
            t = _mutate_table(_table([_fields(f) for f in fs]), mutation, key, rng)
            try:
                checked = codec._columns_checked(t)
            except DecodeError as exc:
                checked = None
                assert "FootholdSet.footholds" in str(exc), exc
            fast = codec._columns_fast(t)
            assert fast == checked, (key, fast is None)
            data = _frame("FootholdSet", _set_body([], t))  # type: ignore[arg-type]
            if checked is None:
                reason = check_rejected(data, "FootholdSet.footholds")
                assert "internal" not in reason
            elif mutation == "none":
                back = codec.decode(data)
                assert isinstance(back, FootholdSet) and list(back.footholds) == fs

    check()


def test_layouts_are_cached_per_counts_and_give_the_right_rows() -> None:
    rng = np.random.default_rng(3)
    polys = [ConvexFoothold.from_polygon(
        rng.uniform(-0.01, 0.01, (k, 2)) + np.column_stack(
            [np.cos(np.arange(k) * 2 * np.pi / k), np.sin(np.arange(k) * 2 * np.pi / k)]),
        (0, 0, 1), 0.1 * k, k) for k in range(3, 10)]
    for _ in range(30):  # alternating layouts, uniform and mixed, reuse cached index arrays
        pick = [polys[int(j)] for j in rng.integers(0, len(polys), int(rng.integers(1, 6)))]
        if rng.random() < 0.3:
            pick = [pick[0]] * len(pick)
        fs = FootholdSet(Header(), tuple(pick))
        back = codec.decode(codec.encode(fs))
        assert back == fs
        assert all(f.A.base is not None and not f.A.flags.writeable for f in back.footholds)


# ----------------------------------------------------------------------------- fuzz


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=512), st.sampled_from(sorted(MESSAGE_TYPES)))
def test_random_bytes_raise_only_decode_error(data: bytes, name: str) -> None:
    typed = PREAMBLE + b"\x95" + bytes([0xa0 | len(name)]) + name.encode()
    for d in (data, PREAMBLE + data, typed + data):
        try:
            codec.decode(d)
        except DecodeError as exc:
            assert "internal" not in str(exc), exc


def test_mutated_valid_frames_raise_only_decode_error_or_decode() -> None:
    rng = np.random.default_rng(7)
    fs = FootholdSet(Header(seq=5), tuple(ConvexFoothold.from_polygon(
        np.array([[0, 0], [0.3, 0], [0.3, 0.2], [0, 0.2]]) + i, (0, 0.1, 1), 0.2, i)
        for i in range(4)), stage_latency_s={"a": 0.1})
    seeds = [codec.encode(m) for m in (
        fs, codec.decode(_frame("RobotState", _robot_body())),
        PointCloudFrame(Header(), rng.normal(size=(8, 3)), np.eye(4), image_shape=(2, 4)),
        ServiceStatus(Header(), counters={"a": 1}, stage_latency_ms={"b": 2.0}),
        ErrorReply(Header(), code="decode_error", reason="x"), Request(Header()))]
    outcomes = {"ok": 0, "rejected": 0}
    for _ in range(4000):
        d = bytearray(seeds[int(rng.integers(len(seeds)))])
        op = rng.integers(4)
        if op == 0:  # flip bytes
            for j in rng.integers(0, len(d), size=int(rng.integers(1, 4))):
                d[j] ^= int(rng.integers(1, 256))
        elif op == 1:  # truncate
            d = d[: int(rng.integers(0, len(d)))]
        elif op == 2:  # insert random bytes
            j = int(rng.integers(0, len(d)))
            d[j:j] = rng.bytes(int(rng.integers(1, 16)))
        else:  # overwrite a byte with a msgpack type marker
            d[int(rng.integers(4, len(d)))] = int(rng.choice([0xc0, 0xc1, 0xc3, 0xcb, 0xd9, 0xdc,
                                                              0xde, 0xc4, 0x90, 0x80]))
        try:
            codec.decode(bytes(d))
        except DecodeError as exc:
            assert "internal" not in str(exc), exc
            outcomes["rejected"] += 1
        else:
            outcomes["ok"] += 1
    # Most mutations must be caught; a few (a flipped bit in a float) are valid messages.
    assert outcomes["rejected"] > 3000


def test_the_example_frame_in_protocol_md_is_what_the_codec_writes() -> None:
    import pathlib

    text = (pathlib.Path(codec.__file__).parent / "PROTOCOL.md").read_text()
    block = text.split("<!-- example-frame -->", 1)[1].split("```")[1]
    data = bytes.fromhex(block.strip())
    msg = Request(Header(seq=7, stamp_ns=10, frame_id="odom"), kind="status")
    assert codec.encode(msg) == data
    assert codec.decode(data) == msg


def test_shoelace_gather_gives_the_areas_of_the_reference_formula_bit_for_bit() -> None:
    """The certificate's one gather (layout index) vs the 1-D products and sums per column.

    ``_check_table`` (and the certificate before the gather) sums ``x * y[nxt]`` and
    ``x[nxt] * y`` with ``np.add.reduceat`` over the vertex column; the gathered (2, K)
    sums must be those very doubles, and the gather's x and y rows the vertex columns.
    """
    rng = np.random.default_rng(11)
    for _ in range(40):
        ks = rng.integers(3, 65, int(rng.integers(1, 30)))
        ms = rng.integers(3, 65, len(ks))
        F, M, K = len(ks), int(ms.sum()), int(ks.sum())
        lay = codec._Layout(bytes(ms.tolist()), bytes(ks.tolist()))
        flat = rng.normal(0.0, 10.0 ** rng.uniform(-3, 3), 3 * F + 3 * M + 3 * K)
        T = flat[lay.shoelace_idx]
        s = np.add.reduceat(T[0] * T[1], lay.v_starts, axis=1)
        V = flat[3 * F + 3 * M:].reshape(K, 3)
        x, y = V[:, 0], V[:, 1]
        starts = np.cumsum(np.r_[0, ks[:-1]])
        nxt = np.concatenate([np.r_[a + 1:a + k, a] for a, k in zip(starts, ks, strict=True)])
        assert np.array_equal(lay.nxt, nxt) and np.array_equal(lay.v_starts, starts)
        assert np.array_equal(s[0], np.add.reduceat(x * y[nxt], starts))
        assert np.array_equal(s[1], np.add.reduceat(x[nxt] * y, starts))
        assert np.array_equal(T[0, 0], x) and np.array_equal(T[1, 1], y)
