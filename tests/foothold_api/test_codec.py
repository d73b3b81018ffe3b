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
        assert data[:4] == b"FH\x01\x00"
        back = codec.decode(data)
        assert type(back) is type(msg)
        assert back == msg
        assert codec.encode(back) == data  # one encoding per message
        assert len(data) <= codec.MAX_BYTES_BY_TYPE[name]

    check()


# ----------------------------------------------------------------------------- spec by hand


def _arr(a: np.ndarray, dtype: str) -> dict[str, object]:
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _frame(name: str, body: object, seq: int = 3, stamp: int = 44, frame_id: str = "odom",
           version: int = 1) -> bytes:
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


def _square_body(**over: object) -> dict[str, object]:
    V = np.array([[0, 0, 0.3], [1, 0, 0.3], [1, 1, 0.3], [0, 1, 0.3]], float)
    A = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float)
    body: dict[str, object] = {
        "id": 9, "normal": _arr(np.array([0, 0, 1.0]), "<f8"), "offset": 0.3,
        "A": _arr(A, "<f8"), "c": _arr(np.array([0, 1, 1, 0.0]), "<f8"),
        "vertices": _arr(V, "<f8"), "area_m2": 1.0,
    }
    body.update(over)
    return body


def _set_body(fhs: list[object], **over: object) -> dict[str, object]:
    body: dict[str, object] = {"footholds": fhs, "map_stamp_ns": 12, "drift_offset_m": 0.0,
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
    msg = codec.decode(_frame("FootholdSet", _set_body([_square_body()])))
    assert isinstance(msg, FootholdSet)
    (f,) = msg.footholds
    ref = ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0, 1), 0.3, 9)
    assert f == ref
    assert msg.stage_latency_s == {"crop": 0.001} and msg.map_stamp_ns == 12
    assert codec.encode(msg) == _frame("FootholdSet", _set_body([_square_body()]))


# ----------------------------------------------------------------------------- rejections


def check_rejected(data: object, *words: str) -> str:
    with pytest.raises(DecodeError) as info:
        codec.decode(data)  # type: ignore[arg-type]
    reason = str(info.value)
    for w in words:
        assert w in reason, reason
    return reason


@pytest.mark.parametrize("data", [b"", b"F", b"FH\x01\x00", b"FH\x01\x00\xc1", b"\x00" * 50,
                                  b"FH\x01\x00\x95\xa7Request", "not bytes", None, 12])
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
    good = codec.encode(Request(Header()))
    check_rejected(b"FH\x02\x00" + good[4:], "unsupported protocol version 2")
    check_rejected(b"FH\x00\x01" + good[4:], "unsupported protocol version 256")
    check_rejected(b"HF" + good[2:], "bad magic")
    # The hand-built frame with a future version too.
    check_rejected(_frame("RobotState", _robot_body(), version=2), "version")


def test_oversized_frames_are_rejected_before_parsing_and_per_type() -> None:
    check_rejected(b"FH\x01\x00" + b"\x00" * codec.MAX_MESSAGE_BYTES, "exceed the cap")
    # A Request frame is tiny; 3 kB of it is over the Request cap even if well formed.
    check_rejected(_frame("Request", {"kind": "s" * 3000}), "Request cap")
    # The type's cap applies before the body is parsed.
    check_rejected(b"FH\x01\x00\x95\xabFootholdSet" + b"\xc0" * (3 * 1024 * 1024),
                   "FootholdSet cap")
    # Only the canonical one-byte array header and fixstr type let a decoder find the type.
    check_rejected(b"FH\x01\x00\xdc\x00\x05\xa7Request", "fixarray")
    check_rejected(b"FH\x01\x00\x95\xd9\x07Request", "fixstr")
    # A tighter cap from the caller.
    data = codec.encode(Request(Header()))
    with pytest.raises(DecodeError, match="exceed the cap"):
        codec.decode(data, max_bytes=len(data) - 1)


def test_caps_on_counts_and_strings() -> None:
    sq = _square_body()
    check_rejected(_frame("FootholdSet", _set_body([sq] * 257)), "max_array_len")
    big = np.zeros((65, 3))
    check_rejected(_frame("FootholdSet", _set_body([_square_body(vertices=_arr(big, "<f8"))])),
             "vertices.shape[0]")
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
    check_rejected(b"FH\x01\x00" + b"\x91" * 100_000 + b"\xc0", "fixarray")
    # Behind a valid start (a type whose cap allows 100 kB), the parser's depth limit acts.
    head = b"FH\x01\x00\x95\xafPointCloudFrame\x00\x00\xa4odom"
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
    sq = _square_body()
    check_rejected(_frame("FootholdSet", _set_body([sq], drift_offset_m=float("nan"))), "finite")
    check_rejected(_frame("FootholdSet", _set_body([sq], stage_latency_s={"a": float("inf")})),
             "finite")
    V = np.array([[0, 0, np.nan], [1, 0, 0.3], [1, 1, 0.3], [0, 1, 0.3]])
    check_rejected(_frame("FootholdSet", _set_body([_square_body(vertices=_arr(V, "<f8"))])), "NaN")
    check_rejected(_frame("FootholdSet", _set_body([_square_body(offset=float("nan"))])), "finite")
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
    check_rejected(_frame("FootholdSet", _set_body([_square_body(offset=1)])), "float64")
    data = b"FH\x01\x00" + msgpack.packb(["Request", 0, 0, "odom", {"kind": msgpack.ExtType(
        1, b"x")}], use_bin_type=True)
    check_rejected(data, "ext")
    with pytest.raises(DecodeError, match="unexpected message type"):
        codec.decode(codec.encode(Request(Header())), expect=("RobotState",))


def test_invalid_geometry_is_rejected() -> None:
    cw = np.array([[0, 0, 0.3], [0, 1, 0.3], [1, 1, 0.3], [1, 0, 0.3]], float)
    for over, word in [
        ({"vertices": _arr(cw, "<f8")}, "counter-clockwise"),
        ({"normal": _arr(np.array([0, 0, 2.0]), "<f8")}, "unit"),
        ({"normal": _arr(np.array([0, 0, -1.0]), "<f8")}, "positive z"),
        ({"A": _arr(np.array([[0, -2], [1, 0], [0, 1], [-1, 0]], float), "<f8")}, "unit norm"),
        ({"c": _arr(np.zeros(3), "<f8")}, "rows"),
        ({"id": -1}, "id"),
    ]:
        check_rejected(_frame("FootholdSet", _set_body([_square_body(**over)])), word)


def test_encode_refuses_non_messages() -> None:
    with pytest.raises(MessageError, match="not a protocol message"):
        codec.encode(Header())  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- fast path


_MUTATIONS = ["none", "scale_normal", "flip_normal", "reverse", "nan", "inf", "row_scale",
              "drop_row", "drop_c", "collinear", "tiny_normal_error", "few_vertices", "big_id"]


@SETTINGS
@given(footholds(), st.sampled_from(_MUTATIONS), st.integers(0, 2**32 - 1))
def test_foothold_decoding_accepts_exactly_what_the_constructor_accepts(
    f: ConvexFoothold, mutation: str, seed: int
) -> None:
    """codec's per-foothold validation mirrors ConvexFoothold.__post_init__ (see codec)."""
    rng = np.random.default_rng(seed)
    n, A, c, V = f.normal.copy(), f.A.copy(), f.c.copy(), f.vertices.copy()
    offset, fid = f.offset, f.foothold_id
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
    body = {"id": fid, "normal": _arr(n, "<f8"), "offset": offset, "A": _arr(A, "<f8"),
            "c": _arr(c, "<f8"), "vertices": _arr(V, "<f8"), "area_m2": f.area_m2}
    try:
        ref = ConvexFoothold(normal=n, offset=offset, A=A, c=c, vertices=V, foothold_id=fid,
                             area_m2=f.area_m2)
    except MessageError:
        ref = None
    # The mutated foothold sits among valid ones (the codec validates a set in one batch).
    others = [_square_body(id=j) for j in range(int(rng.integers(0, 4)))]
    pos = int(rng.integers(0, len(others) + 1))
    bodies = others[:pos] + [body] + others[pos:]
    try:
        got = codec.decode(_frame("FootholdSet", _set_body(bodies)))
    except DecodeError as exc:
        assert ref is None, f"codec rejected what the constructor accepts: {exc}"
        assert "internal" not in str(exc)
        assert f"footholds[{pos}]" in str(exc), exc
    else:
        assert ref is not None, f"codec accepted what the constructor rejects ({mutation})"
        assert isinstance(got, FootholdSet) and got.footholds[pos] == ref
        assert len(got.footholds) == len(bodies)
        assert not got.footholds[pos].vertices.flags.writeable


_STRUCT_MUTATIONS = ["none", "dtype_f4", "dtype_list", "shape_bool", "shape_float",
                     "shape_tuple_len", "short_data", "data_str", "missing_key", "extra_key",
                     "array_extra_key", "id_float", "id_bool", "id_negative", "offset_int",
                     "area_nan", "c_rows", "too_many_rows", "not_a_map", "cols"]


def _mutate_structure(body: dict[str, object], mutation: str, rng: np.random.Generator
                      ) -> object:
    """One structural corruption of a foothold map (or of one of its array maps)."""
    b: dict[str, object] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in body.items()}
    field = str(rng.choice(["normal", "A", "c", "vertices"]))
    arr = b[field]
    assert isinstance(arr, dict)
    shape = list(arr["shape"])  # type: ignore[call-overload]
    if mutation == "dtype_f4":
        arr["dtype"] = "<f4"
    elif mutation == "dtype_list":
        arr["dtype"] = ["<f8"]  # unhashable
    elif mutation == "shape_bool":
        arr["shape"] = [True, *shape[1:]] if field == "normal" else [shape[0], True][:len(shape)]
    elif mutation == "shape_float":
        arr["shape"] = [float(shape[0]), *shape[1:]]
    elif mutation == "shape_tuple_len":
        arr["shape"] = [*shape, 1]
    elif mutation == "short_data":
        arr["data"] = arr["data"][:-8]  # type: ignore[index]
    elif mutation == "data_str":
        arr["data"] = "x" * len(arr["data"])  # type: ignore[arg-type]
    elif mutation == "missing_key":
        del b[str(rng.choice(sorted(b)))]
    elif mutation == "extra_key":
        b["extra"] = 1
    elif mutation == "array_extra_key":
        arr["order"] = "C"
    elif mutation == "id_float":
        b["id"] = 1.0
    elif mutation == "id_bool":
        b["id"] = True
    elif mutation == "id_negative":
        b["id"] = -1
    elif mutation == "offset_int":
        b["offset"] = 0
    elif mutation == "area_nan":
        b["area_m2"] = math.nan
    elif mutation == "c_rows":
        c = b["c"]
        assert isinstance(c, dict)
        b["c"] = {**c, "shape": [c["shape"][0] - 1], "data": c["data"][8:]}  # type: ignore[index]
    elif mutation == "too_many_rows":
        k = ConvexFoothold.MAX_VERTICES + 1
        arr["shape"], arr["data"] = [k, *shape[1:]], bytes(8 * k * (shape[1:] or [1])[0])
    elif mutation == "not_a_map":
        return [1, 2, 3]
    elif mutation == "cols":
        if len(shape) == 2:
            arr["shape"] = [shape[0] * shape[1] // 1, 1]
    return b


@SETTINGS
@given(st.lists(footholds(), min_size=1, max_size=5), st.sampled_from(_STRUCT_MUTATIONS),
       st.integers(0, 2**32 - 1))
def test_fast_structure_check_accepts_exactly_what_the_checked_path_accepts(
    fs: list[ConvexFoothold], mutation: str, seed: int
) -> None:
    """codec._columns_fast (column passes) vs codec._columns_checked (one foothold at a time)."""
    rng = np.random.default_rng(seed)
    bodies: list[object] = [
        {"id": f.foothold_id, "normal": _arr(f.normal, "<f8"), "offset": f.offset,
         "A": _arr(f.A, "<f8"), "c": _arr(f.c, "<f8"), "vertices": _arr(f.vertices, "<f8"),
         "area_m2": f.area_m2} for f in fs]
    pos = int(rng.integers(len(bodies)))
    bodies[pos] = _mutate_structure(bodies[pos], mutation, rng)  # type: ignore[arg-type]
    try:
        checked = codec._columns_checked(bodies)
    except DecodeError as exc:
        checked = None
        assert f"footholds[{pos}]" in str(exc), exc
    try:
        fast = codec._columns_fast(bodies)
    except (KeyError, TypeError):  # decode() hands these to the checked path
        fast = None
    assert fast == checked
    if mutation == "none":
        assert checked is not None
        back = codec.decode(_frame("FootholdSet", _set_body(bodies)))
        assert isinstance(back, FootholdSet) and list(back.footholds) == fs


# ----------------------------------------------------------------------------- fuzz


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=512), st.sampled_from(sorted(MESSAGE_TYPES)))
def test_random_bytes_raise_only_decode_error(data: bytes, name: str) -> None:
    typed = b"FH\x01\x00\x95" + bytes([0xa0 | len(name)]) + name.encode()
    for d in (data, b"FH\x01\x00" + data, typed + data):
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
