"""Terrain ground truth against independent brute-force geometry."""

from __future__ import annotations

import doctest
import json
import math

import numpy as np
import pytest
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

import sim.terrain as terrain_mod
from foothold_api.errors import ConfigError
from sim.terrain import (
    TERRAIN_NAMES,
    Box,
    Ramp,
    Terrain,
    TerrainError,
    clip_convex_polygon,
    make_terrain,
)


def _corners(prim: Box | Ramp) -> np.ndarray:
    """Footprint corners computed here from the primitive's raw fields."""
    cx, cy = prim.center_xy
    sx, sy = prim.size_xy
    c, s = math.cos(prim.yaw_rad), math.sin(prim.yaw_rad)
    out = []
    for lx, ly in ((-sx / 2, -sy / 2), (sx / 2, -sy / 2), (sx / 2, sy / 2), (-sx / 2, sy / 2)):
        out.append((cx + c * lx - s * ly, cy + s * lx + c * ly))
    return np.array(out)


def _brute_height(t: Terrain, xy: np.ndarray) -> np.ndarray:
    """Height by point-in-polygon (cross products) and a plane through 3 top corners."""
    out = np.full(len(xy), -np.inf)
    for prim in t.primitives:
        cor = _corners(prim)
        if isinstance(prim, Box):
            top = np.full(4, prim.z_top_m)
        else:
            # Corners 0 and 3 are at local -x (start), 1 and 2 at +x (end).
            top = np.array([prim.z_start_m, prim.z_end_m, prim.z_end_m, prim.z_start_m])
        # Plane z = a x + b y + d through three top corners.
        a, b, d = np.linalg.solve(np.column_stack([cor[:3], np.ones(3)]), top[:3])
        for k, p in enumerate(xy):
            inside = True
            for i in range(4):
                e = cor[(i + 1) % 4] - cor[i]
                w = p - cor[i]
                if e[0] * w[1] - e[1] * w[0] < -1e-9:
                    inside = False
                    break
            if inside:
                out[k] = max(out[k], a * p[0] + b * p[1] + d)
    fill = np.nan if t.ground_height_m is None else t.ground_height_m
    return np.where(np.isneginf(out), fill, out)


def _yawed_terrain(seed: int) -> Terrain:
    """Rotated boxes and ramps on a grid of cells small enough never to overlap."""
    rng = np.random.default_rng(seed)
    prims: list[Box | Ramp] = []
    for i in range(4):
        for j in range(3):
            size = rng.uniform(0.2, 0.6, 2)  # diagonal < 0.85 < cell pitch 1.0
            args = dict(center_xy=(i * 1.0, j * 1.0), size_xy=tuple(size),
                        yaw_rad=float(rng.uniform(-np.pi, np.pi)))
            if rng.uniform() < 0.5:
                prims.append(Box(**args, z_top_m=float(rng.uniform(0, 0.3)), z_bottom_m=-0.5))
            else:
                z0, z1 = rng.uniform(0, 0.3, 2)
                prims.append(Ramp(**args, z_start_m=float(z0), z_end_m=float(z1),
                                  z_bottom_m=-0.5))
    return Terrain(prims, ground_height_m=-0.1)


ALL_TERRAINS = [(n, {}) for n in TERRAIN_NAMES] + [
    ("stairs", {"rise_m": 0.15, "tread_m": 0.5, "direction": "down"}),
    ("stairs", {"rise_m": 0.15, "tread_m": 1.0, "direction": "up_down"}),
    ("curb", {"direction": "up_down"}),
    ("slope", {"direction": "up_down", "angle_deg": 15.0}),
    ("stepping_stones", {"height_jitter_m": 0.05, "seed": 3, "ground_height_m": -0.5}),
    ("random", {"seed": 7}),
    ("random", {"seed": 11, "gap_probability": 0.5, "split_probability": 0.5}),
]


@pytest.mark.parametrize(("name", "params"), ALL_TERRAINS)
def test_heights_match_brute_force(name: str, params: dict) -> None:
    t = make_terrain(name, **params)
    rng = np.random.default_rng(1)
    lo, hi = t.bounds_xy
    xy = rng.uniform(lo - 0.5, hi + 0.5, size=(600, 2))
    np.testing.assert_allclose(t.height(xy), _brute_height(t, xy), atol=1e-12, equal_nan=True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_yawed_primitives_heights_and_faces(seed: int) -> None:
    t = _yawed_terrain(seed)
    rng = np.random.default_rng(seed + 100)
    xy = rng.uniform(-0.6, 3.6, size=(1500, 2))
    np.testing.assert_allclose(t.height(xy), _brute_height(t, xy), atol=1e-12)
    assert np.any(t.height(xy) == -0.1)  # some points fall on the ground plane
    for f, prim in zip(t.faces(), t.primitives, strict=True):
        # Face corners are the primitive's top corners (from its 8 vertices).
        np.testing.assert_allclose(f.vertices, prim.vertices()[4:], atol=1e-12)
        assert f.area_m2 == pytest.approx(prim.size_xy[0] * prim.size_xy[1], rel=1e-12)
        # The normal is perpendicular to every top edge and points up.
        edges = np.diff(np.vstack([f.vertices, f.vertices[:1]]), axis=0)
        np.testing.assert_allclose(edges @ f.normal, 0.0, atol=1e-12)
        assert f.normal[2] > 0 and np.linalg.norm(f.normal) == pytest.approx(1.0)


def _assert_convex_ccw(v: np.ndarray) -> None:
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    assert np.all(cross > -1e-12), cross


@pytest.mark.parametrize(("name", "params"), ALL_TERRAINS)
def test_faces_convex_areas_and_on_surface(name: str, params: dict) -> None:
    t = make_terrain(name, **params)
    faces = t.faces()
    assert [f.face_id for f in faces] == list(range(len(t.primitives)))
    union = unary_union([Polygon(_corners(p)) for p in t.primitives])
    assert sum(f.area_m2 for f in faces) == pytest.approx(union.area, rel=1e-9)
    for f in faces:
        _assert_convex_ccw(f.vertices_xy)
        centroid = f.vertices_xy.mean(axis=0)
        assert float(t.height(centroid)) == pytest.approx(float(f.height_at(centroid)), abs=1e-12)
        fh = f.to_foothold()
        assert fh.foothold_id == f.face_id
        assert fh.area_m2 == pytest.approx(Polygon(f.vertices_xy).area, rel=1e-12)


@pytest.mark.parametrize(("name", "params"), ALL_TERRAINS[:8])
def test_footholds_in_window_match_shapely_clip(name: str, params: dict) -> None:
    t = make_terrain(name, **params)
    rng = np.random.default_rng(5)
    lo, hi = t.bounds_xy
    for _ in range(10):
        c = rng.uniform(lo, hi)
        h = float(rng.uniform(0.2, 1.5))
        win = box(c[0] - h, c[1] - h, c[0] + h, c[1] + h)
        fhs = t.footholds_in_window(c, h)
        ref = {}
        for f in t.faces():
            a = Polygon(f.vertices_xy).intersection(win).area
            if a >= 1e-6:
                ref[f.face_id] = a
        assert [x.foothold_id for x in fhs] == sorted(ref)
        for x in fhs:
            assert x.area_m2 == pytest.approx(ref[x.foothold_id], rel=1e-9, abs=1e-12)
            _assert_convex_ccw(x.vertices[:, :2])
            assert np.all(np.abs(x.vertices[:, :2] - c) <= h + 1e-12)
            # Vertices lie on the face's plane and are on a steppable face.
            assert np.all(t.is_on_steppable_face(x.vertices, tol_m=1e-9))


def test_clip_against_shapely_random_polygons() -> None:
    rng = np.random.default_rng(9)
    for _ in range(50):
        ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 9))))
        poly = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(0.2, 2.0)
        lo = rng.uniform(-1.5, 0.5, 2)
        hi = lo + rng.uniform(0.1, 2.0, 2)
        out = clip_convex_polygon(poly, lo, hi)
        ref = Polygon(poly).intersection(box(lo[0], lo[1], hi[0], hi[1])).area
        got = Polygon(out).area if len(out) >= 3 else 0.0
        assert got == pytest.approx(ref, abs=1e-12)


def test_stairs_heights_up_down_and_tread() -> None:
    for tread in (1.0, 0.5):
        up = make_terrain("stairs", rise_m=0.15, tread_m=tread, n_steps=4, direction="up")
        xs = 1.5 + tread * (np.arange(4) + 0.5)
        np.testing.assert_allclose(up.height(np.column_stack([xs, 0 * xs])),
                                   0.15 * np.arange(1, 5), atol=1e-12)
        down = make_terrain("stairs", rise_m=0.15, tread_m=tread, n_steps=4, direction="down")
        np.testing.assert_allclose(down.height(np.column_stack([xs, 0 * xs])),
                                   -0.15 * np.arange(1, 5), atol=1e-12)
    ud = make_terrain("stairs", rise_m=0.1, tread_m=0.5, n_steps=3, direction="up_down",
                      landing_m=1.0)
    xs = np.array([1.0, 1.75, 2.25, 3.0, 3.75, 4.25, 5.0])
    np.testing.assert_allclose(ud.height(np.column_stack([xs, 0 * xs])),
                               [0, 0.1, 0.2, 0.3, 0.2, 0.1, 0.0], atol=1e-12)


def test_curb_default_is_9cm_and_slope_angle() -> None:
    t = make_terrain("curb")
    assert t.params["rise_m"] == 0.09
    assert float(t.height([[1.6, 0.0]])[0]) == pytest.approx(0.09)
    s = make_terrain("slope", angle_deg=10.0, length_m=3.0)
    ramp = s.ramps()[0]
    assert math.degrees(math.acos(ramp.top_plane()[0][2])) == pytest.approx(10.0)
    assert float(s.height([3.0, 0.0])) == pytest.approx(1.5 * math.tan(math.radians(10.0)))


def test_stepping_stones_gaps_are_void_or_floor() -> None:
    t = make_terrain("stepping_stones", gap_x_m=0.2, stone_length_m=0.4)
    # The first gap is between start_x_m = 1.5 and 1.7.
    assert np.isnan(t.height([1.6, 0.0]))
    assert float(t.height([1.9, 0.0])) == 0.0
    t2 = make_terrain("stepping_stones", gap_x_m=0.2, ground_height_m=-0.5)
    assert float(t2.height([1.6, 0.0])) == -0.5


def test_random_same_seed_same_terrain_and_different_seed_differs() -> None:
    a = make_terrain("random", seed=4).to_json()
    assert make_terrain("random", seed=4).to_json() == a
    assert make_terrain("random", seed=5).to_json() != a


@pytest.mark.parametrize(("name", "params"), ALL_TERRAINS)
def test_json_round_trip(name: str, params: dict) -> None:
    t = make_terrain(name, **params)
    text = t.to_json()
    t2 = Terrain.from_json(text)
    assert t2 == t and t2.to_json() == text
    rng = np.random.default_rng(0)
    xy = rng.uniform(*t.bounds_xy, size=(200, 2))
    assert np.array_equal(t.height(xy), t2.height(xy), equal_nan=True)
    assert json.loads(text)["name"] == name


def test_yawed_json_round_trip_is_exact() -> None:
    t = _yawed_terrain(3)
    t2 = Terrain.from_json(t.to_json())
    assert t2 == t and t2.ground_height_m == -0.1
    for a, b in zip(t.faces(), t2.faces(), strict=True):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.normal, b.normal)


def test_is_on_steppable_face() -> None:
    t = make_terrain("stairs", rise_m=0.15, tread_m=0.5)
    p = np.array([[1.75, 0.3, 0.15], [1.75, 0.3, 0.15 + 0.02], [1.75, 0.3, 0.15 - 0.005],
                  [-10.0, 0.0, 0.0]])
    assert t.is_on_steppable_face(p, tol_m=0.01).tolist() == [True, False, True, False]
    assert t.is_on_steppable_face(p.reshape(2, 2, 3), tol_m=0.01).shape == (2, 2)


def test_bad_input_raises() -> None:
    with pytest.raises(ConfigError, match="valid keys"):
        make_terrain("stairs", rise=0.1)
    with pytest.raises(ConfigError, match="valid names"):
        make_terrain("mountains")
    with pytest.raises(ConfigError):
        make_terrain("stairs", direction="sideways")
    with pytest.raises(TerrainError, match="overlap"):
        Terrain([Box(center_xy=(0, 0), size_xy=(1, 1)), Box(center_xy=(0.5, 0), size_xy=(1, 1))])
    Terrain([Box(center_xy=(0, 0), size_xy=(1, 1)), Box(center_xy=(1, 0), size_xy=(1, 1))])
    t = make_terrain("flat")
    with pytest.raises(TerrainError, match="NaN"):
        t.height([[np.nan, 0.0]])
    with pytest.raises(TerrainError, match="shape"):
        t.height([1.0, 2.0, 3.0])
    with pytest.raises(TerrainError, match="JSON"):
        Terrain.from_json("{not json")
    with pytest.raises(TerrainError, match="format"):
        Terrain.from_json('{"format": "other", "version": 1}')
    with pytest.raises(TerrainError, match="type"):
        Terrain.from_json(json.dumps({"format": "footholds.terrain", "version": 1,
                                      "primitives": [{"type": "sphere"}]}))
    with pytest.raises(TerrainError):
        Box(center_xy=(0, 0), size_xy=(1, 1), z_top_m=0.0, z_bottom_m=0.1)
    with pytest.raises(TerrainError):
        t.footholds_in_window((0.0, 0.0), -1.0)


def test_doctests() -> None:
    res = doctest.testmod(terrain_mod, optionflags=doctest.ELLIPSIS)
    assert res.attempted > 0 and res.failed == 0
