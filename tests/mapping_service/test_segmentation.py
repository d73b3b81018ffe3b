"""Steppability, regions and the whole segmentation stage on analytic terrains."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from footholds.cli import main
from mapping_service.elevation_image import GridGeometry, HeightGrid, load_height_grid
from mapping_service.segmentation import (
    SteppabilityConfig,
    recover_edge_cells,
    shift_mask,
    steppability,
)
from mapping_service.terrain_segmentation import (
    TerrainSegmentationConfig,
    TerrainSegmenter,
    segment_terrain,
)

RES = 0.04


def _grid(h: np.ndarray, res: float = RES) -> HeightGrid:
    return HeightGrid.from_array(h, res)


def _slope(deg: float, n: int = 100) -> np.ndarray:
    i = np.arange(n, dtype=float)[:, None] * np.ones((1, n))
    return i * RES * math.tan(math.radians(deg))


# ---------------------------------------------------------------- grid convention


def test_grid_map_convention_matches_the_data_readme() -> None:
    g = GridGeometry.grid_map((500, 400), 0.04)
    lx, ly = 500 * 0.04, 400 * 0.04
    for i, j in [(0, 0), (3, 7), (499, 399)]:
        x, y = g.cell_center(i, j)
        assert abs(x - (lx / 2 - (i + 0.5) * 0.04)) < 1e-12
        assert abs(y - (ly / 2 - (j + 0.5) * 0.04)) < 1e-12
    xs, ys = g.cell_centers()
    assert xs[0, 0] == xs.max() and ys[0, 0] == ys.max()
    pts = np.array([[0.3, -1.2], [-5.0, 2.0]])
    np.testing.assert_allclose(g.index_to_xy(g.xy_to_index(pts)), pts, atol=1e-12)


def test_lower_corner_convention() -> None:
    g = GridGeometry.lower_corner((10, 20), 0.1, corner_xy=(1.0, 2.0))
    np.testing.assert_allclose(g.cell_center(0, 0), [1.05, 2.05])
    np.testing.assert_allclose(g.cell_center(9, 19), [1.95, 3.95])
    assert g.index_of(np.array([[1.04, 2.16]])).tolist() == [[0, 1]]


def test_load_png_and_npy(tmp_path) -> None:
    img = np.zeros((20, 30), np.uint8)
    img[0, 0] = 255
    img[19, 29] = 51
    cv2.imwrite(str(tmp_path / "t.png"), img)
    g = load_height_grid(tmp_path / "t.png", 0.04, 1.25)
    assert g.heights.shape == (20, 30)
    assert abs(g.heights[0, 0] - 1.25) < 1e-12 and abs(g.heights[19, 29] - 0.25) < 1e-12
    x, y = g.geometry.cell_center(0, 0)
    assert x > 0 and y > 0
    arr = np.full((5, 6), 0.2)
    arr[1, 1] = np.nan
    np.save(tmp_path / "h.npy", arr)
    g2 = load_height_grid(tmp_path / "h.npy", 0.05)
    assert np.isnan(g2.heights[1, 1]) and g2.valid.sum() == 29
    with pytest.raises(ValueError):
        load_height_grid(tmp_path / "missing.png", 0.04)
    with pytest.raises(ValueError):
        HeightGrid(np.zeros((3, 3)), GridGeometry.grid_map((4, 4), 0.1))


# ---------------------------------------------------------------- per-cell classification


def test_pca_moments_match_brute_force_eigh() -> None:
    rng = np.random.default_rng(0)
    z = np.cumsum(rng.normal(scale=0.01, size=(30, 30)), axis=0)
    valid = np.ones(z.shape, bool)
    for k in (3, 5):
        st = steppability(z, z, valid, RES, SteppabilityConfig(window_cells=k, max_step_m=0))
        r = k // 2
        for i, j in [(5, 5), (10, 17), (20, 8), (r, 29 - r)]:
            di, dj = np.mgrid[-r:r + 1, -r:r + 1]
            pts = np.c_[di.ravel() * RES, dj.ravel() * RES, z[i - r:i + r + 1, j - r:j + r + 1]
                        .ravel()]
            c = np.cov(pts.T, bias=True)
            w, v = np.linalg.eigh(c)
            n = v[:, 0] * np.sign(v[2, 0])
            assert abs(st.roughness_m[i, j] - math.sqrt(max(w[0], 0))) < 1e-9
            assert abs(st.inclination_rad[i, j] - math.acos(min(n[2], 1.0))) < 1e-6


@pytest.mark.parametrize("deg", [0.0, 10.0, 25.0, 45.0])
def test_inclination_of_a_plane(deg: float) -> None:
    z = _slope(deg, 20)
    st = steppability(z, z, np.ones(z.shape, bool), RES, SteppabilityConfig(max_step_m=0))
    np.testing.assert_allclose(st.inclination_rad[2:-2, 2:-2], math.radians(deg), atol=1e-7)
    assert st.roughness_m[2:-2, 2:-2].max() < 1e-6


def test_jump_marks_both_sides_of_a_step() -> None:
    z = np.zeros((10, 10))
    z[:, 5:] = 0.06
    st = steppability(z, z, np.ones(z.shape, bool), RES, SteppabilityConfig(edge_recovery_cells=0))
    assert st.jump[:, 4].all() and st.jump[:, 5].all() and not st.jump[:, :4].any()
    assert not st.safe[:, 4:6].any()
    # With edge recovery (default) the upper cell of the pair is given back, the lower not.
    st = steppability(z, z, np.ones(z.shape, bool), RES)
    assert st.jump[:, 4].all() and st.jump[:, 5].all()
    assert st.safe[:, 5].all() and not st.safe[:, 4].any()
    assert st.safe[:, :4].all() and st.safe[:, 6:].all()


def _safe_pairs_across_jumps(safe: np.ndarray, z: np.ndarray, max_step: float) -> int:
    rows = safe[1:] & safe[:-1] & (np.abs(np.diff(z, axis=0)) > max_step)
    cols = safe[:, 1:] & safe[:, :-1] & (np.abs(np.diff(z, axis=1)) > max_step)
    return int(rows.sum() + cols.sum())


def test_edge_recovery_keeps_a_straddling_cell_unsafe() -> None:
    # The riser lies inside column 8: its cell reads the mean of both sides.
    z = np.zeros((16, 16))
    z[:, 8] = 0.075
    z[:, 9:] = 0.15
    ok = np.ones(z.shape, bool)
    off = steppability(z, z, ok, RES, SteppabilityConfig(edge_recovery_cells=0)).safe
    on = steppability(z, z, ok, RES).safe
    # Without recovery the window and crease tests lose two cells on each side of the
    # mixed one.
    assert not off[:, 6:11].any() and off[:, :6].all() and off[:, 11:].all()
    # With it (two rings), every tread cell comes back and the mixed cell stays unsafe.
    assert on[:, :8].all() and on[:, 9:].all() and not on[:, 8].any()
    assert _safe_pairs_across_jumps(on, z, 0.04) == 0


def test_edge_recovery_follows_the_neighbour_plane() -> None:
    # A 10 degree ramp known safe in columns < 6; rings to the right continue its plane.
    n = 12
    g = math.tan(math.radians(10.0)) * RES
    j = np.arange(n, dtype=float)[None, :] * np.ones((n, 1))
    z = g * j
    safe = np.zeros((n, n), bool)
    safe[:, :6] = True
    su = np.zeros((n, n))
    sv = np.full((n, n), g)
    valid = np.ones((n, n), bool)
    out = recover_edge_cells(safe, z, z, su, sv, z, valid, 3, 0.005, 0.04)
    assert out[:, :9].all() and not out[:, 9:].any()
    # Heights 6 mm off the plane in column 7: ring 1 (column 6) only.
    z2 = z.copy()
    z2[:, 7:] += 0.006
    out = recover_edge_cells(safe, z2, z, su, sv, z2, valid, 3, 0.005, 0.04)
    assert out[:, :7].all() and not out[:, 7:].any()
    # Unobserved cells are never recovered.
    valid[:, 6] = False
    out = recover_edge_cells(safe, z, z, su, sv, z, valid, 3, 0.005, 0.04)
    assert not out[:, 6:].any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_edge_recovery_never_joins_a_jump(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Random blocks of random heights 0-0.2 m: every recovered mask is free of safe
    # 4-neighbour pairs across a jump, and only grows the window-test mask.
    z = np.kron(rng.uniform(0.0, 0.2, (6, 6)), np.ones((7, 7)))
    z += rng.normal(0.0, 0.002, z.shape)
    ok = np.ones(z.shape, bool)
    off = steppability(z, z, ok, RES, SteppabilityConfig(edge_recovery_cells=0)).safe
    on = steppability(z, z, ok, RES).safe
    assert not (off & ~on).any()
    assert on.sum() > off.sum()
    assert _safe_pairs_across_jumps(on, z, 0.04) == 0


def test_hysteresis_keeps_previously_safe_cells() -> None:
    z = _slope(32.0, 20)  # just above the 30 degree limit
    valid = np.ones(z.shape, bool)
    cfg = SteppabilityConfig(hysteresis=0.2, max_step_m=0)
    # Border cells see a replicated (flatter) window: compare the interior.
    inner = (slice(2, -2), slice(2, -2))
    assert not steppability(z, z, valid, RES, cfg).safe[inner].any()
    prev = np.zeros(z.shape, bool)
    prev[5:10, 5:10] = True
    st = steppability(z, z, valid, RES, cfg, previous_safe=prev)
    np.testing.assert_array_equal(st.safe[inner], prev[inner])
    # Beyond the relaxed limit the previous mask does not help.
    z2 = _slope(37.0, 20)
    assert not steppability(z2, z2, valid, RES, cfg, previous_safe=prev).safe[inner].any()


def test_curvature_term_rejects_the_foot_of_a_step() -> None:
    z = np.zeros((40, 40))
    z[:, 20:] = 0.03
    z = cv2.GaussianBlur(z, (0, 0), 3.0)
    base = SteppabilityConfig(max_step_m=0, max_roughness_m=0.05)
    curv = SteppabilityConfig(max_step_m=0, max_roughness_m=0.05, use_curvature=True,
                              max_curvature_per_m=0.2)  # peak ~0.44 /m here
    valid = np.ones(z.shape, bool)
    a = steppability(z, z, valid, RES, base).safe
    b = steppability(z, z, valid, RES, curv).safe
    assert a.all()
    assert not b.all() and b[:, :5].all()


def test_shift_mask() -> None:
    m = np.zeros((5, 5), bool)
    m[1, 2] = True
    s = shift_mask(m, 2, -1)
    assert s[3, 1] and s.sum() == 1
    assert not shift_mask(m, 10, 0).any()


# ---------------------------------------------------------------- whole stage


def test_flat_plane_gives_one_foothold() -> None:
    res = segment_terrain(_grid(np.full((80, 80), 0.3)))
    assert len(res.footholds) == 1
    f = res.footholds[0]
    np.testing.assert_allclose(f.vertices[:, 2], 0.3, atol=1e-6)
    # 3.2 m square minus margin and simplification tolerance on each side.
    side = 80 * RES - 2 * (0.05 + 0.5 * RES)
    assert abs(f.area_m2 - side * side) < 1e-6


def test_step_of_15cm_gives_two_footholds_at_the_right_heights() -> None:
    h = np.zeros((80, 100))
    h[:, 50:] = 0.15
    res = segment_terrain(_grid(h))
    assert len(res.footholds) == 2
    zs = sorted(float(np.mean(f.vertices[:, 2])) for f in res.footholds)
    assert abs(zs[0] - 0.0) < 0.01 and abs(zs[1] - 0.15) < 0.01
    for f in res.footholds:
        assert f.normal[2] > 0.9999


def test_20_degree_slope_steppable_40_not() -> None:
    r20 = segment_terrain(_grid(_slope(20.0)))
    r40 = segment_terrain(_grid(_slope(40.0)))
    assert len(r20.footholds) == 1
    assert len(r40.footholds) == 0
    f = r20.footholds[0]
    assert abs(math.degrees(math.acos(f.normal[2])) - 20.0) < 0.1
    # Plane height matches the terrain at the foothold's centre.
    g = _grid(_slope(20.0))
    c = f.vertices[:, :2].mean(axis=0)
    i, j = g.geometry.index_of(c[None])[0]
    ij = g.geometry.xy_to_index(c[None])[0]
    expect = ij[0] * RES * math.tan(math.radians(20.0))
    assert 0 <= i < 100 and 0 <= j < 100
    assert abs(float(f.height_at(c)) - expect) < 0.01


def _blocks(rng: np.random.Generator, n: int = 120) -> np.ndarray:
    h = np.zeros((n, n))
    for _ in range(12):
        i, j = rng.integers(0, n - 20, 2)
        a, b = rng.integers(8, 30, 2)
        h[i:i + a, j:j + b] = rng.uniform(0.05, 0.4)
    return h


@pytest.mark.parametrize("seed", range(3))
def test_margin_from_every_unsafe_cell(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h = _blocks(rng)
    h[rng.random(h.shape) < 0.002] = np.nan
    grid = _grid(h)
    res = segment_terrain(grid)
    assert res.footholds
    margin = TerrainSegmentationConfig().regions.margin_m
    x, y = grid.geometry.cell_centers()
    unsafe = ~res.safe
    ux, uy = x[unsafe], y[unsafe]
    half = 0.5 * RES
    for f in res.footholds:
        v = f.vertices[:, :2]
        # Vertices, edge points and interior points of the foothold.
        t = np.linspace(0, 1, 9)[:, None, None]
        edges = (v[None] * (1 - t) + np.roll(v, -1, axis=0)[None] * t).reshape(-1, 2)
        w = rng.dirichlet(np.ones(v.shape[0]), size=50)
        pts = np.vstack([edges, w @ v])
        dx = np.maximum(np.abs(pts[:, None, 0] - ux[None]) - half, 0)
        dy = np.maximum(np.abs(pts[:, None, 1] - uy[None]) - half, 0)
        d = np.sqrt(dx * dx + dy * dy).min()
        assert d >= margin - 0.01, (f.foothold_id, d)
        # Also inside the map by the margin.
        lo = np.array([x.min(), y.min()]) - half
        hi = np.array([x.max(), y.max()]) + half
        assert np.all(pts >= lo + margin - 0.01) and np.all(pts <= hi - margin + 0.01)


def test_segmenter_keeps_ids_when_the_map_recentres() -> None:
    rng = np.random.default_rng(4)
    world = _blocks(rng, 160)
    seg = TerrainSegmenter()
    ids = []
    for shift in (0, 2, 4):
        # The robot moves +x by `shift` cells; the grid_map rows run along -x.
        crop = world[20 - shift:140 - shift, 20:140]
        centre = (shift * RES, 0.0)
        grid = HeightGrid.from_array(crop, RES, center_xy=centre)
        res = seg.process(grid)
        ids.append({f.foothold_id: f for f in res.footholds})
    for a, b in zip(ids, ids[1:], strict=False):
        common = set(a) & set(b)
        assert len(common) >= 0.8 * min(len(a), len(b))
        for k in common:
            assert abs(float(np.mean(a[k].vertices[:, 2])) - float(np.mean(b[k].vertices[:, 2]))
                       ) < 0.01


def test_all_invalid_map_is_an_error() -> None:
    with pytest.raises(ValueError):
        segment_terrain(_grid(np.full((10, 10), np.nan)))


def test_cli_segment_npy(tmp_path) -> None:
    h = np.zeros((60, 60))
    h[:, 30:] = 0.2
    np.save(tmp_path / "h.npy", h)
    out = tmp_path / "f.json"
    rc = main(["segment", str(tmp_path / "h.npy"), "--resolution-m", "0.04", "--json", str(out),
               "--plot", str(tmp_path / "f.png")])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["n_footholds"] == 2
    zs = sorted(np.mean(np.asarray(f["vertices"])[:, 2]) for f in data["footholds"])
    assert abs(zs[0]) < 0.01 and abs(zs[1] - 0.2) < 0.01
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_previous_mask_is_moved_with_the_map() -> None:
    # The previous safe mask must land on the same world cells after recentring.
    rng = np.random.default_rng(6)
    world = _blocks(rng, 160)
    seg = TerrainSegmenter()
    g1 = HeightGrid.from_array(world[20:140, 20:140], RES, center_xy=(0.0, 0.0))
    r1 = seg.process(g1)
    # The map moves by 3 cells along +x and 2 along -y.
    g2 = HeightGrid.from_array(world[17:137, 22:142], RES, center_xy=(3 * RES, -2 * RES))
    prev = seg._previous_on(g2.geometry)
    assert prev is not None
    x1, y1 = g1.geometry.cell_centers()
    idx = g2.geometry.index_of(np.c_[x1[r1.safe], y1[r1.safe]])
    ok = (idx >= 0).all(axis=1) & (idx < 120).all(axis=1)
    assert ok.sum() > 0.9 * r1.safe.sum()
    assert prev[idx[ok, 0], idx[ok, 1]].all()
    assert prev.sum() == ok.sum()
    # The world did not change: the same cells are safe again.
    r2 = seg.process(g2)
    assert (r2.safe[idx[ok, 0], idx[ok, 1]]).mean() > 0.99


def test_hysteresis_through_the_segmenter() -> None:
    cfg = TerrainSegmentationConfig(steppability=SteppabilityConfig(hysteresis=0.2))
    seg = TerrainSegmenter(cfg)
    assert len(seg.process(_grid(_slope(25.0, 60))).footholds) == 1
    # Steeper than 30 degrees: kept only because the previous frame was safe.
    assert len(seg.process(_grid(_slope(33.0, 60))).footholds) == 1
    seg.reset()
    assert len(seg.process(_grid(_slope(33.0, 60))).footholds) == 0


@pytest.mark.parametrize("seed", range(3))
def test_core_pruning_keeps_the_margin_polygons(seed: int, monkeypatch) -> None:
    """Dropping cells far from every core cell (porous fringe) keeps the polygons.

    Reference: the same extraction tracing every safe cell (pruning disabled).
    Every reference polygon point lies in a core cell (the margin exceeds one
    cell), so the pruned polygons may differ only by the simplification.
    """
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(seed)
    n = 100
    safe = np.zeros((n, n), bool)
    safe[10:60, 10:70] = True  # a solid block
    safe[60:95, 5:95] = rng.random((35, 90)) < 0.7  # porous fringe next to it
    safe[20:30, 30:40] = False  # a hole
    heights = np.zeros((n, n))
    geom = GridGeometry.grid_map((n, n), RES, (0.0, 0.0))
    cfg = seg.RegionConfig()
    pruned = seg.extract_regions(safe, heights, geom, cfg)
    core, near = seg._core_cells(safe.astype(np.uint8), cfg.margin_m / RES,
                                 (cfg.margin_m + 2 * cfg.simplify_tolerance_cells * RES) / RES,
                                 63)
    assert near.sum() < safe.sum()  # the fringe is really pruned
    monkeypatch.setattr(seg, "_core_cells", lambda *a, **k: (None, None))
    full = seg.extract_regions(safe, heights, geom, cfg)
    a_pruned = sum(r.polygon.area for r in pruned.regions)
    a_full = sum(r.polygon.area for r in full.regions)
    assert a_full > 1.0
    assert abs(a_pruned - a_full) <= 0.01 * a_full
    from shapely import union_all
    sym = union_all([r.polygon for r in pruned.regions]).symmetric_difference(
        union_all([r.polygon for r in full.regions]))
    assert sym.area <= 0.01 * a_full


@pytest.mark.parametrize("seed", range(3))
def test_vectorised_lattice_rings_match_the_per_ring_trace(seed: int) -> None:
    """All contours at once give the same corners as one contour at a time."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(seed)
    comp = rng.random((40, 50)) < 0.75  # many holes, diagonal contacts
    h, w = comp.shape
    lat = np.zeros((2 * h + 3, 2 * w + 3), np.uint8)
    lat[2:-1:2, 2:-1:2] = comp
    lat = cv2.dilate(lat, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(lat, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    assert len(contours) > 10
    pq, rid = seg._lattice_rings(contours, lat)
    assert np.all(np.diff(rid) >= 0)
    for k, cnt in enumerate(contours):
        np.testing.assert_array_equal(pq[rid == k], seg._lattice_ring(cnt, lat))


@pytest.mark.parametrize("seed", range(3))
def test_diagonal_contacts_are_broken_and_outlines_valid(seed: int) -> None:
    """After _break_diagonal_contacts no two cells touch only at a corner, and the
    traced outline is a valid polygon without a make_valid repair."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(seed)
    mask = rng.random((60, 60)) < 0.6
    t = seg._break_diagonal_contacts(mask)
    assert not np.any(t & ~mask)  # only drops cells
    assert (mask & ~t).sum() <= 0.2 * mask.sum()
    a, b, c, d = t[:-1, :-1], t[:-1, 1:], t[1:, :-1], t[1:, 1:]
    assert not np.any(a & d & ~b & ~c) and not np.any(b & c & ~a & ~d)
    geom = GridGeometry.grid_map(t.shape, RES, (0.0, 0.0))
    n, lab = cv2.connectedComponents(t.astype(np.uint8), connectivity=4)
    big = np.argmax(np.bincount(lab.ravel())[1:]) + 1
    comp = lab == big
    calls = []
    real = seg.shapely.make_valid
    seg.shapely.make_valid = lambda g: calls.append(g) or real(g)
    try:
        out = seg._component_outline(comp, 0, 0, geom)
    finally:
        seg.shapely.make_valid = real
    assert not calls and out.is_valid
    assert out.area == pytest.approx(comp.sum() * RES * RES, rel=1e-12)


def test_label_planes_match_fit_plane_per_component() -> None:
    """Batched per-label moments give fit_plane's plane, RMS and the max-error flag."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(4)
    n = 80
    geom = GridGeometry.grid_map((n, n), RES, (1.5, -2.0))
    x, y = geom.cell_centers()
    z = 0.3 + 0.2 * x - 0.1 * y + rng.normal(scale=0.004, size=(n, n))
    z[40:, :] += 0.3 * (x[40:, :] - 1.0) ** 2  # a curved part
    safe = (rng.random((n, n)) < 0.9).astype(np.uint8)
    safe[39:41, :] = 0
    k, labels = cv2.connectedComponents(safe, connectivity=4)
    keep = np.bincount(labels.ravel(), minlength=k) >= 3
    keep[0] = False
    normals, offsets, rms, bent = seg._label_planes(labels, keep, z, geom, 0.025)
    assert keep.sum() >= 2 and bent.any() and not bent[keep].all()
    for lab in np.flatnonzero(keep):
        m = labels == lab
        pts = np.column_stack([x[m], y[m], z[m]])
        nr, br, rr = seg.fit_plane(pts)
        np.testing.assert_allclose(normals[lab], nr, atol=1e-9)
        assert offsets[lab] == pytest.approx(br, abs=1e-9)
        assert rms[lab] == pytest.approx(rr, abs=1e-9)
        assert bent[lab] == (np.abs(pts @ nr - br).max() > 0.025)


@pytest.mark.parametrize("seed", range(4))
def test_compressed_contours_give_the_full_trace_rings(seed: int) -> None:
    """CHAIN_APPROX_SIMPLE contours (run ends) give the same lattice rings as the full
    pixel chains, with the loop version and the vectorised one."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(seed)
    comp = rng.random((40, 50)) < (0.75 if seed % 2 else 0.9)
    if seed >= 2:
        comp = seg._break_diagonal_contacts(comp)
    h, w = comp.shape
    lat = np.zeros((2 * h + 3, 2 * w + 3), np.uint8)
    lat[2:-1:2, 2:-1:2] = comp
    lat = cv2.dilate(lat, np.ones((3, 3), np.uint8))
    full, _ = cv2.findContours(lat, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    simple, _ = cv2.findContours(lat, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    assert len(full) == len(simple) > 10
    assert sum(c.shape[0] for c in simple) < sum(c.shape[0] for c in full)
    pq, rid = seg._lattice_rings(simple, lat)
    for k, (cf, cs) in enumerate(zip(full, simple, strict=True)):
        ref = seg._lattice_ring(cf, lat)
        np.testing.assert_array_equal(seg._lattice_ring_list(cs, lat), ref)
        np.testing.assert_array_equal(pq[rid == k], ref)


def test_region_cache_gives_the_uncached_output() -> None:
    """Frames through a TerrainSegmenter with its region cache give exactly the footholds,
    ids and pieces of one without it, while unchanged treads are reused."""
    rng = np.random.default_rng(8)
    world = _blocks(rng, 160)
    frames = []
    for k in range(5):
        h = world[20:140, 20:140].copy() + rng.normal(scale=0.001, size=(120, 120))
        if k >= 2:
            h[30:36, 40:46] += 0.3  # a new obstacle on one region from frame 2
        frames.append(HeightGrid.from_array(h, RES))
    # Frame 3 is frame 2 again (every set unchanged); frame 4 moves the map by 2 cells.
    frames[3] = frames[2]
    frames[4] = HeightGrid.from_array(world[18:138, 20:140], RES, center_xy=(2 * RES, 0.0))
    cached, plain = TerrainSegmenter(), TerrainSegmenter()
    plain.cache = None
    for grid in frames:
        a, b = cached.process(grid), plain.process(grid)
        assert [f.foothold_id for f in a.footholds] == [f.foothold_id for f in b.footholds]
        for fa, fb in zip(a.footholds, b.footholds, strict=True):
            np.testing.assert_array_equal(fa.vertices, fb.vertices)
            np.testing.assert_array_equal(fa.normal, fb.normal)
        assert [r.polygon.wkb for r in a.regions] == [r.polygon.wkb for r in b.regions]
        assert [len(p) for p in a.pieces] == [len(p) for p in b.pieces]
    assert cached.cache is not None and cached.cache.hits >= len(a.regions)
    assert cached.cache.misses > 0


def _recover_reference(safe, z, pz, su, sv, d, valid, rings, tol, max_step):
    """Edge recovery cell by cell, as recover_edge_cells documents it (plain loops)."""
    h, w = safe.shape
    s = safe.copy()
    pz, su, sv = pz.copy(), su.copy(), sv.copy()
    free = valid & ~safe
    nbs = ((1, 0), (-1, 0), (0, 1), (0, -1))

    def inside(i, j):
        return 0 <= i < h and 0 <= j < w

    for _ in range(rings):
        ring = [(i, j) for i in range(h) for j in range(w) if free[i, j]
                and any(inside(i + a, j + b) and s[i + a, j + b] for a, b in nbs)]
        best = {}
        for i, j in ring:
            errs = [abs(z[i, j] - (pz[i + a, j + b] - su[i + a, j + b] * a
                                   - sv[i + a, j + b] * b))
                    if inside(i + a, j + b) and s[i + a, j + b] else math.inf for a, b in nbs]
            k = int(np.argmin(errs))
            if errs[k] <= tol:
                best[(i, j)] = k
        cand = set(best)
        if max_step > 0:
            def dropped(i, j, cand=cand):
                for a, b in nbs:
                    p = (i + a, j + b)
                    if inside(*p) and abs(d[p] - d[i, j]) > max_step and (
                            s[p] or (p in cand and d[i, j] < d[p])):
                        return True
                return False
            cand = {c for c in cand if not dropped(*c)}
        cand = {(i, j) for i, j in cand if sum(
            inside(i + a, j + b) and (s[i + a, j + b] or (i + a, j + b) in cand)
            for a, b in nbs) >= 2}
        if not cand:
            break
        for i, j in sorted(cand):
            a, b = nbs[best[(i, j)]]
            n = (i + a, j + b)
            pz[i, j] = pz[n] - su[n] * a - sv[n] * b
            su[i, j], sv[i, j] = su[n], sv[n]
        for c in cand:
            s[c] = True
            free[c] = False
    return s


@pytest.mark.parametrize("seed", [3, 4, 5, 6])
def test_edge_recovery_matches_a_cell_by_cell_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 18
    # Blocks of random heights and slopes: ties, jumps, teeth and the map border.
    z = np.kron(rng.uniform(0.0, 0.12, (3, 3)), np.ones((6, 6))) + rng.normal(0, 0.004, (n, n))
    safe = rng.random((n, n)) < 0.45
    valid = rng.random((n, n)) < 0.9
    su = rng.normal(0, 0.004, (n, n))
    sv = rng.normal(0, 0.004, (n, n))
    for step in (0.04, 0.0):
        out = recover_edge_cells(safe, z, z, su, sv, z, valid, 3, 0.008, step)
        ref = _recover_reference(safe, z, z, su, sv, z, valid, 3, 0.008, step)
        assert out.sum() > safe.sum()
        np.testing.assert_array_equal(out, ref)


def _split_planes_reference(pts, nrm, cfg, min_cells):
    """The plain version of segmentation._split_planes: every round bins the remaining cells."""
    from mapping_service.segmentation import fit_plane

    remaining = np.ones(pts.shape[0], dtype=bool)
    cos_lim = math.cos(math.radians(10.0))
    out = []
    for _ in range(4 * cfg.max_planes_per_region):
        if len(out) >= cfg.max_planes_per_region:
            break
        idx = np.flatnonzero(remaining)
        if idx.size < min_cells:
            break
        n_loc = nrm[idx]
        b_loc = np.einsum("ij,ij->i", n_loc, pts[idx])
        key = (np.round(n_loc[:, 0] / 0.05).astype(np.int64) * 64
               + np.round(n_loc[:, 1] / 0.05).astype(np.int64)) * 1_000_003 \
            + np.round(b_loc / 0.02).astype(np.int64)
        _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
        seed = idx[inv.ravel() == int(np.argmax(counts))]
        if seed.size < 3:
            remaining[seed] = False
            continue
        n, b, _ = fit_plane(pts[seed])
        inl = idx
        for _refit in range(2):
            ok = (np.abs(pts[idx] @ n - b) < cfg.max_plane_error_m) & (nrm[idx] @ n > cos_lim)
            inl = idx[ok]
            if inl.size < 3:
                break
            n, b, _ = fit_plane(pts[inl])
        if inl.size < min_cells:
            remaining[seed] = False
            continue
        rms = float(np.sqrt(np.mean((pts[inl] @ n - b) ** 2)))
        out.append((inl, n, b, rms))
        remaining[inl] = False
        remaining[seed] = False
    return out


@pytest.mark.parametrize("seed", range(3))
def test_split_planes_match_the_round_by_round_reference(seed: int) -> None:
    """Bins found once and recounted per round: the same planes, inliers and RMS."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(seed)
    n_pts = 3000
    xy = rng.uniform(0.0, 3.0, (n_pts, 2))
    # Three planes (a floor, a ramp, a raised block) plus scattered clutter.
    which = rng.integers(0, 4, n_pts)
    z = np.select([which == 0, which == 1, which == 2],
                  [0.02 * xy[:, 0], 0.3 * xy[:, 0] - 0.2, np.full(n_pts, 0.4)],
                  rng.uniform(-0.5, 0.5, n_pts))
    z += rng.normal(scale=0.003, size=n_pts)
    grad = np.select([which == 0, which == 1, which == 2], [0.02, 0.3, 0.0],
                     rng.uniform(-1.0, 1.0, n_pts))
    nrm = np.column_stack([-grad, rng.normal(scale=0.01, size=n_pts), np.ones(n_pts)])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = np.column_stack([xy, z])
    cfg = seg.RegionConfig()
    got = seg._split_planes(pts, nrm, cfg, 60)
    ref = _split_planes_reference(pts, nrm, cfg, 60)
    assert len(ref) >= 3
    assert len(got) == len(ref)
    for (i1, n1, b1, r1), (i2, n2, b2, r2) in zip(got, ref, strict=True):
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_allclose(n1, n2, rtol=0, atol=1e-12)
        assert b1 == pytest.approx(b2, abs=1e-12) and r1 == pytest.approx(r2, abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_extract_regions_outlines_are_valid_without_checks(seed: int) -> None:
    """The traced cell sets are contact-free, so the outlines whose validity test is
    skipped (single rings) are valid, and each is the exact union of its cells."""
    import shapely as shp

    import mapping_service.segmentation as seg

    rng = np.random.default_rng(seed)
    n = 90
    # Separate discs with ragged fringes: many corner-only contacts between safe cells.
    ii, jj = np.mgrid[0:n, 0:n]
    safe = np.zeros((n, n), dtype=bool)
    for ci in (15, 45, 75):
        for cj in (15, 45, 75):
            r = rng.uniform(6.0, 10.0)
            dist = np.hypot(ii - ci + rng.uniform(-2, 2), jj - cj + rng.uniform(-2, 2))
            safe |= (dist <= r) | ((dist <= r + 2.5) & (rng.random((n, n)) < 0.4))
    geom = GridGeometry.grid_map((n, n), RES, (0.0, 0.0))
    calls = []
    real = seg._component_outline

    def spy(comp, i0, j0, geometry, contact_free=False):
        out = real(comp, i0, j0, geometry, contact_free)
        calls.append((comp.copy(), i0, j0, contact_free, out))
        return out

    seg._component_outline = spy
    try:
        seg.extract_regions(safe, np.zeros((n, n)), geom, seg.RegionConfig(margin_m=0.0))
    finally:
        seg._component_outline = real
    single = [c for c in calls if c[4] is not None and c[4].geom_type == "Polygon"
              and len(c[4].interiors) == 0]
    assert len(single) >= 3
    for comp, _i0, _j0, contact_free, out in calls:
        a, b, c, d = comp[:-1, :-1], comp[:-1, 1:], comp[1:, :-1], comp[1:, 1:]
        assert not (contact_free and (np.any(a & d & ~b & ~c) or np.any(b & c & ~a & ~d)))
        assert out is not None and shp.is_valid(out)
        assert out.area == pytest.approx(comp.sum() * RES * RES, rel=1e-12)


def test_compiled_single_ring_walk_gives_the_opencv_trace_ring() -> None:
    """The corner walk of a contact-free cell set gives the ring of the OpenCV trace
    (same start, direction and corners) when the set is one ring, and declines otherwise."""
    import cv2

    import mapping_service.segmentation as seg

    rng = np.random.default_rng(47)
    n_single = n_other = 0
    for _ in range(1500):
        h, w = (int(v) for v in rng.integers(1, 14, 2))
        m = seg._break_diagonal_contacts(rng.random((h, w)) < rng.uniform(0.3, 0.95))
        if not m.any():
            continue
        pq, single = seg._k_single_ring(np.ascontiguousarray(m))
        lat = np.zeros((2 * h + 3, 2 * w + 3), np.uint8)
        lat[2:-1:2, 2:-1:2] = m
        lat = cv2.dilate(lat, np.ones((3, 3), np.uint8))
        contours, _ = cv2.findContours(lat, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        assert single == (len(contours) == 1)
        if single:
            np.testing.assert_array_equal(pq, seg._lattice_ring_list(contours[0], lat))
            n_single += 1
        else:
            n_other += 1
    assert n_single > 200 and n_other > 200


def test_compiled_local_planes_match_the_numpy_expressions() -> None:
    """_k_local_planes gives the whole-map NumPy expressions' doubles (sign bits included)
    on random window moments, flat and degenerate windows among them."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(53)
    shape = (60, 70)
    res = 0.04
    s = res * res * (9 - 1) / 12.0
    mean = rng.normal(scale=0.3, size=shape)
    mu = rng.normal(scale=0.02, size=shape)
    mv = rng.normal(scale=0.02, size=shape)
    sq = mean * mean + rng.exponential(1e-4, size=shape)
    sq[:5] = mean[:5] * mean[:5]  # zero variance: c clipped at 0
    mu[:3, :10] = mv[:3, :10] = 0.0
    # The reference: the NumPy formulation of rounds 1-4.
    a = mu * res
    b = mv * res
    c = np.maximum(sq - mean * mean, 0.0)
    half = 0.5 * (s + c)
    aa = a * a
    bb = b * b
    t = ((c - s) * 0.5) ** 2 + aa + bb
    lam = np.maximum(half - np.sqrt(t), 0.0)
    nz = s - lam
    nrm = np.sqrt((aa + bb) + nz * nz)
    inv_n = np.divide(1.0, nrm, out=np.zeros_like(nrm), where=nrm > 0)
    ref = (a, b, lam, nz, -a * inv_n, -b * inv_n, nz * inv_n)
    got = seg._k_local_planes(mean, mu, mv, sq, res, s)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_array_equal(g, r)
        np.testing.assert_array_equal(np.signbit(g), np.signbit(r))


def test_compiled_label_moments_match_bincount() -> None:
    """_k_label_moments' per-label sums are np.bincount's, bit for bit."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(59)
    n_lab = 40
    lab = rng.integers(0, n_lab, 20000).astype(np.intp)
    p = np.ascontiguousarray(rng.normal(size=(3, lab.size)) * [[3.0], [3.0], [0.5]])
    counts, sums = seg._k_label_moments(lab, p, n_lab)
    np.testing.assert_array_equal(counts, np.bincount(lab, minlength=n_lab))
    col = 0
    for k in range(3):
        np.testing.assert_array_equal(sums[:, col], np.bincount(lab, p[k], minlength=n_lab))
        col += 1
    for a in range(3):
        for b in range(a, 3):
            np.testing.assert_array_equal(sums[:, col],
                                          np.bincount(lab, p[a] * p[b], minlength=n_lab))
            col += 1


def test_compiled_jump_and_crease_marks_match_the_pair_formulation() -> None:
    """_k_jump_crease marks both cells of each flagged 4-neighbour pair, as the
    whole-map np.diff formulation does."""
    import mapping_service.segmentation as seg

    rng = np.random.default_rng(61)
    shape = (50, 45)
    d = np.round(rng.normal(scale=0.05, size=shape), 2)
    nrm = rng.normal(size=(3,) + shape) * [[[0.05]], [[0.05]], [[1.0]]]
    nrm /= np.linalg.norm(nrm, axis=0)
    nx, ny, nz = (np.ascontiguousarray(c) for c in nrm)
    cos_lim = float(np.cos(np.radians(5.0)))
    jump, crease = seg._k_jump_crease(d, nx, ny, nz, 0.04, cos_lim, True, True)

    def marks(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        out = np.zeros(shape, dtype=bool)
        out[:-1] |= rows
        out[1:] |= rows
        out[:, :-1] |= cols
        out[:, 1:] |= cols
        return out

    np.testing.assert_array_equal(jump, marks(np.abs(np.diff(d, axis=0)) > 0.04,
                                              np.abs(np.diff(d, axis=1)) > 0.04))
    dot_x = nx[1:] * nx[:-1] + ny[1:] * ny[:-1] + nz[1:] * nz[:-1]
    dot_y = nx[:, 1:] * nx[:, :-1] + ny[:, 1:] * ny[:, :-1] + nz[:, 1:] * nz[:, :-1]
    np.testing.assert_array_equal(crease, marks(dot_x < cos_lim, dot_y < cos_lim))
    assert jump.any() and not jump.all() and crease.any() and not crease.all()
    off_j, off_c = seg._k_jump_crease(d, nx, ny, nz, 0.04, cos_lim, False, False)
    assert not off_j.any() and not off_c.any()
