"""Invariants of the message dataclasses (independent of the codec)."""

from __future__ import annotations

import numpy as np
import pytest

from foothold_api.errors import MessageError
from foothold_api.messages import (
    ConvexFoothold,
    FootholdSet,
    Header,
    PointCloudFrame,
    Request,
    RobotState,
    halfspaces_from_ccw,
)


def _tilted_foothold() -> ConvexFoothold:
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    hexagon = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 7)[:-1]])
    return ConvexFoothold.from_polygon(hexagon[::-1] * 0.3, n, offset=0.2, foothold_id=7)


def test_from_polygon_geometry_matches_definitions() -> None:
    f = _tilted_foothold()
    # Counter-clockwise order is restored from a clockwise input.
    assert f.vertices.shape == (6, 3)
    # Vertices lie on the plane n.p = b.
    np.testing.assert_allclose(f.vertices @ f.normal, f.offset, atol=1e-12)
    # Regular hexagon of circumradius r has area 3*sqrt(3)/2 r^2.
    assert f.area_m2 == pytest.approx(1.5 * np.sqrt(3) * 0.3**2, rel=1e-12)
    # Every vertex is on the boundary: max of A v - c is 0; the centroid is inside.
    slack = f.vertices[:, :2] @ f.A.T - f.c
    assert np.max(slack) == pytest.approx(0.0, abs=1e-12)
    assert f.contains_xy(np.zeros(2))
    assert not f.contains_xy(np.array([0.31, 0.0]))
    np.testing.assert_allclose(f.height_at(f.vertices[:, :2]), f.vertices[:, 2], atol=1e-12)


def test_halfspaces_of_unit_square() -> None:
    A, c = halfspaces_from_ccw(np.array([[0, 0], [2, 0], [2, 1], [0, 1]], float))
    np.testing.assert_allclose(A, [[0, -1], [1, 0], [0, 1], [-1, 0]], atol=1e-15)
    np.testing.assert_allclose(c, [0, 2, 1, 0], atol=1e-15)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"normal": [0.0, 0.0, 2.0]}, "unit vector"),
        ({"normal": [0.0, 0.0, -1.0]}, "positive z"),
        ({"A": np.ones((4, 2))}, "unit norm"),
        ({"c": [0.0, 1.0]}, "expected shape"),
        ({"vertices": np.zeros((4, 3))}, "counter-clockwise"),
        ({"offset": float("nan")}, "finite"),
        ({"foothold_id": -1}, "foothold_id"),
    ],
)
def test_foothold_rejects_bad_fields(change: dict, match: str) -> None:
    f = ConvexFoothold.from_polygon(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float),
                                    (0, 0, 1), 0.0)
    fields = dict(normal=f.normal, offset=f.offset, A=f.A, c=f.c, vertices=f.vertices,
                  foothold_id=f.foothold_id, area_m2=f.area_m2)
    fields.update(change)
    with pytest.raises(MessageError, match=match):
        ConvexFoothold(**fields)


def test_arrays_are_read_only_and_equality_is_by_value() -> None:
    f = _tilted_foothold()
    with pytest.raises(ValueError):
        f.vertices[0, 0] = 1.0
    s1 = FootholdSet(Header(1, 2), (f,), stage_latency_s={"segment": 0.001})
    s2 = FootholdSet(Header(1, 2), (_tilted_foothold(),), stage_latency_s={"segment": 0.001})
    assert s1 == s2
    assert s1 != FootholdSet(Header(1, 3), (f,))


def test_robot_state_and_cloud_validation() -> None:
    eye = np.eye(4)
    st = RobotState(Header(), eye, np.zeros(6), eye, eye, stance="right")
    assert st.stance_foot_pose is st.right_foot_pose
    bad_rot = eye.copy()
    bad_rot[0, 0] = 2.0
    with pytest.raises(MessageError, match="orthonormal"):
        RobotState(Header(), bad_rot, np.zeros(6), eye, eye)
    with pytest.raises(MessageError, match="stance"):
        RobotState(Header(), eye, np.zeros(6), eye, eye, stance="both")  # type: ignore[arg-type]
    with pytest.raises(MessageError, match="NaN or inf"):
        RobotState(Header(), eye, np.full(6, np.nan), eye, eye)
    pts = np.zeros((6, 3), np.float32)
    pts[2] = np.nan  # invalid pixels are allowed as NaN
    PointCloudFrame(Header(frame_id="camera"), pts, eye, image_shape=(2, 3))
    with pytest.raises(MessageError, match="does not match"):
        PointCloudFrame(Header(), pts, eye, image_shape=(4, 3))
    pts[1] = np.inf
    with pytest.raises(MessageError, match="inf"):
        PointCloudFrame(Header(), pts, eye)
    with pytest.raises(MessageError, match="Header.seq"):
        Header(seq=-1)
    with pytest.raises(MessageError, match="Request.kind"):
        Request(Header(), kind="shutdown")  # type: ignore[arg-type]


def test_trusted_constructor_matches_the_validating_one() -> None:
    """from_trusted_polygon (no checks, plain-Python path) equals from_polygon."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(7)
    for _ in range(200):
        pts = rng.normal(size=(rng.integers(3, 30), 2)) * rng.uniform(0.05, 2.0)
        hull = ConvexHull(pts)
        xy = pts[hull.vertices][:8]  # scipy gives 2D hulls counter-clockwise
        n = rng.normal(size=3)
        n[2] = abs(n[2]) + 0.3
        n /= np.linalg.norm(n)
        offset = float(rng.normal())
        ref = ConvexFoothold.from_polygon(xy, n, offset, foothold_id=5)
        fast = ConvexFoothold.from_trusted_polygon(xy, n, offset, 5, ref.area_m2)
        for name in ("normal", "A", "c", "vertices"):
            a, b = getattr(fast, name), getattr(ref, name)
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=name)
            assert not a.flags.writeable
        assert fast.offset == ref.offset and fast.foothold_id == 5
