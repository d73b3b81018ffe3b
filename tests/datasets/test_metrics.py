"""Foothold-quality metrics on constructed cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.metrics import (
    GridFrame,
    boundary_jitter,
    coverage_metrics,
    elevation_metrics,
    foothold_union_iou,
    latency_stats,
    mask_iou,
    safety_metrics,
    world_from_odom,
)
from foothold_api.messages import ConvexFoothold
from sim.terrain import Box, Terrain, make_terrain


def _square(x0: float, y0: float, x1: float, y1: float, z: float = 0.0, fid: int = 0
            ) -> ConvexFoothold:
    xy = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return ConvexFoothold.from_polygon(xy, (0.0, 0.0, 1.0), z, foothold_id=fid)


def _curb() -> Terrain:
    """Floor at 0 for x in [-1, 1], a 9 cm curb top for x in [1, 2]; y in [-1, 1]."""
    return Terrain([Box((0.0, 0.0), (2.0, 2.0), z_top_m=0.0),
                    Box((1.5, 0.0), (1.0, 2.0), z_top_m=0.09)])


def _translation(dz: float = 0.0, dx: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (dx, 0.0, dz)
    return T


# ------------------------------------------------------------------------------ safety


def test_perfect_footholds_have_precision_one() -> None:
    t = make_terrain("stairs", rise_m=0.15, tread_m=0.5, n_steps=3)
    f = t.footholds_in_window((1.75, 0.0), 0.8)
    s = safety_metrics(f, t, np.eye(4))
    assert s.precision == pytest.approx(1.0, abs=1e-12)
    assert s.worst_height_error_m == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(s.normal_errors_deg, 0.0, atol=1e-6)
    assert s.void_area_m2 == pytest.approx(0.0, abs=1e-12)
    assert s.total_area_m2 == pytest.approx(sum(x.area_m2 for x in f))


def test_foothold_pushed_over_an_edge_loses_the_expected_share() -> None:
    """A 0.4 x 0.4 m floor foothold pushed 5 cm over the curb edge: 1/8 of it is unsafe."""
    t = _curb()
    f = _square(0.65, -0.2, 1.05, 0.2, z=0.0)
    s = safety_metrics([f], t, np.eye(4))
    assert s.precision == pytest.approx(0.35 / 0.40, abs=1e-12)
    assert s.worst_height_error_m == pytest.approx(0.09, abs=1e-12)
    # Same push on the curb top (z = 0.09) over its near edge: the 5 cm strip over the floor.
    g = _square(0.95, -0.2, 1.35, 0.2, z=0.09)
    assert safety_metrics([g], t, np.eye(4)).precision == pytest.approx(0.35 / 0.40, abs=1e-12)
    # Both together: area-weighted.
    both = safety_metrics([f, g], t, np.eye(4))
    assert both.precision == pytest.approx(0.875, abs=1e-12)
    assert both.total_area_m2 == pytest.approx(0.32)


def test_tolerance_band_on_a_tilted_foothold() -> None:
    """A plane tilted along x crosses the 2 cm band: the safe part is the strip |0.1 x| <= 0.02."""
    t = Terrain([Box((0.0, 0.0), (4.0, 4.0), z_top_m=0.0)])
    xy = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    slope = 0.1  # z = 0.1 x: normal (-0.1, 0, 1) normalised, offset 0
    n = np.array([-slope, 0.0, 1.0]) / math.hypot(slope, 1.0)
    f = ConvexFoothold.from_polygon(xy, n, 0.0)
    s = safety_metrics([f], t, np.eye(4))
    assert s.precision == pytest.approx(0.4, abs=1e-9)  # |x| <= 0.2 of a 1 m wide square
    assert s.worst_height_error_m == pytest.approx(0.05, abs=1e-9)
    assert s.normal_errors_deg[0] == pytest.approx(math.degrees(math.atan(slope)), abs=1e-9)


def test_drift_between_odom_and_world_is_undone() -> None:
    """Odom 3 cm above the world: a foothold at odom z 0.03 sits on the world floor."""
    t = _curb()
    f = _square(-0.5, -0.5, 0.5, 0.5, z=0.03)
    T = world_from_odom(np.eye(4), _translation(dz=0.03))
    assert safety_metrics([f], t, T).precision == pytest.approx(1.0)
    assert safety_metrics([f], t, np.eye(4)).precision == pytest.approx(0.0)  # 3 cm > 2 cm


def test_void_area_and_area_outside_polygons() -> None:
    t = Terrain([Box((0.0, 0.0), (1.0, 1.0), z_top_m=0.0)])  # no ground: void beyond |x| > 0.5
    f = _square(0.3, -0.1, 0.7, 0.1)  # half of it over the void
    from shapely.geometry import box

    s = safety_metrics([f], t, np.eye(4), polygons=[box(0.0, -0.5, 0.6, 0.5)])
    assert s.precision == pytest.approx(0.5)
    assert s.void_area_m2 == pytest.approx(0.04)
    assert s.area_outside_polygons_m2 == pytest.approx(0.1 * 0.2)
    empty = safety_metrics([], t, np.eye(4))
    assert math.isnan(empty.precision) and empty.total_area_m2 == 0.0


# ------------------------------------------------------------------------------ coverage


def _grid_for(x0: float, y0: float, n: tuple[int, int], res: float = 0.05) -> GridFrame:
    return GridFrame(n, res, (x0, y0))


def test_perfect_footholds_have_coverage_one() -> None:
    t = _curb()
    grid = _grid_for(-1.0, -1.0, (60, 40))  # x in [-1, 2], y in [-1, 1]
    valid = np.ones(grid.shape, bool)
    # The true faces shrunk by exactly the margin.
    fl = [_square(-0.95, -0.95, 0.95, 0.95), _square(1.05, -0.95, 1.95, 0.95, z=0.09)]
    c = coverage_metrics(fl, valid, grid, t, np.eye(4))
    assert c.recall == pytest.approx(1.0)
    assert c.n_target == c.n_covered > 0
    # Brute force count of targets: centres at distance >= 5 cm inside a face.
    X, Y = grid.centres()
    inside = ((np.abs(Y) <= 0.95 + 1e-12)
              & (((X >= -0.95 - 1e-12) & (X <= 0.95 + 1e-12))
                 | ((X >= 1.05 - 1e-12) & (X <= 1.95 + 1e-12))))
    assert c.n_target == int(inside.sum())


def test_coverage_counts_only_observed_cells_and_half_footholds() -> None:
    t = _curb()
    grid = _grid_for(-1.0, -1.0, (60, 40))
    valid = np.zeros(grid.shape, bool)
    valid[:40] = True  # only the floor (x < 1) is observed
    fl = [_square(-0.95, -0.95, 0.0, 0.95)]  # covers the floor's half with x < 0
    c = coverage_metrics(fl, valid, grid, t, np.eye(4))
    X, Y = grid.centres()
    inner = (X > -0.95) & (X < 0.95) & (np.abs(Y) < 0.95)
    assert c.n_target == int(inner[valid].sum()) == 38 * 38
    assert c.recall == pytest.approx(19 / 38)


# ------------------------------------------------------------------------------ elevation


def test_elevation_metrics_known_errors() -> None:
    t = _curb()
    grid = _grid_for(-1.0, -1.0, (60, 40))
    X, Y = grid.centres()
    true = np.where(X < 1.0, 0.0, 0.09)
    rng = np.random.default_rng(0)
    err = rng.normal(0.0, 0.01, grid.shape)
    var = np.full(grid.shape, 0.01**2)
    valid = np.ones(grid.shape, bool)
    valid[0, 0] = False
    m = elevation_metrics(true + err, var, valid, grid, t, np.eye(4), edge_margin_m=0.0)
    # Cells whose square straddles x = 1 (edge) or leaves the terrain (y or x borders) are apart.
    # Cell edges at 1.0 exactly: no cell straddles, only border cells touch nothing outside.
    scored = valid.copy()
    assert m.n_scored == int(scored.sum())
    e = err[scored]
    assert m.rmse_m == pytest.approx(float(np.sqrt(np.mean(e**2))))
    assert m.mae_m == pytest.approx(float(np.mean(np.abs(e))))
    assert m.within_2sigma == pytest.approx(float(np.mean(np.abs(e) <= 0.02)))
    assert 0.9 < m.within_2sigma < 0.99
    assert m.observed_share == pytest.approx((60 * 40 - 1) / (60 * 40))
    assert m.n_edge == 0 and m.n_void == 0


def test_elevation_metrics_edges_voids_and_drift() -> None:
    t = _curb()
    grid = _grid_for(-1.025, -1.0, (62, 40))  # half-cell shift: cells straddle x = 1 and x = -1
    X, Y = grid.centres()
    T = world_from_odom(np.eye(4), _translation(dz=0.05))  # odom 5 cm above world
    h_odom = np.where(X < 1.0, 0.0, 0.09) + 0.05
    m = elevation_metrics(h_odom, np.full(grid.shape, 1e-4), np.ones(grid.shape, bool),
                          grid, t, T, edge_margin_m=0.0)
    assert m.rmse_m == pytest.approx(0.0, abs=1e-12)
    assert m.n_edge == 40  # the column of cells across x = 1
    # Void: the first column straddles x = -1, the last two straddle or pass x = 2.
    assert m.n_void == 3 * 40
    with pytest.raises(DatasetError):
        elevation_metrics(np.zeros((2, 2)), np.zeros((2, 2)), np.ones((2, 2), bool), grid, t, T)


def test_elevation_metrics_edge_band_and_interior() -> None:
    t = _curb()
    grid = _grid_for(-1.0, -1.0, (60, 40))  # cell sides at x = 1 exactly: no cell straddles
    X, Y = grid.centres()
    true = np.where(X < 1.0, 0.0, 0.09)
    # The two columns beside x = 1 hold a mixed height; every other cell is off by 2 mm.
    beside = np.isclose(X, 0.975) | np.isclose(X, 1.025)
    err = np.where(beside, 0.04, 0.002)
    m = elevation_metrics(true + err, np.full(grid.shape, 1e-4), np.ones(grid.shape, bool),
                          grid, t, np.eye(4), edge_margin_m=0.0)
    assert m.n_edge == 0 and m.n_scored == 60 * 40
    # Band: the two columns beside the curb plus the border cells, whose square grown by one
    # 5 cm cell leaves the terrain (x in [-1, 2], y in [-1, 1]).
    X_s, Y_s = X.ravel(), Y.ravel()
    border = (np.isclose(np.abs(X_s - 0.5), 1.475)) | np.isclose(np.abs(Y_s), 0.975)
    expect_band = np.isclose(X_s, 0.975) | np.isclose(X_s, 1.025) | border
    assert np.array_equal(m.near_edge, expect_band)
    band_err = err.ravel()[expect_band]
    assert m.rmse_near_edge_m == pytest.approx(float(np.sqrt(np.mean(band_err**2))))
    assert m.rmse_interior_m == pytest.approx(0.002)
    assert m.rmse_m == pytest.approx(float(np.sqrt(np.mean(err**2))))


def test_elevation_metrics_edge_margin_moves_the_cells_beside_an_edge_apart() -> None:
    t = _curb()
    for x0, beside in ((-1.0, (0.975, 1.025)), (-1.003, (0.972,)), (-1.0125, ())):
        # Cell sides at x = 1 exactly, 3 mm before it, and cells centred on it.
        grid = _grid_for(x0, -1.0, (60, 40))
        X, Y = grid.centres()
        true = np.where(X < 1.0, 0.0, 0.09)
        near = np.zeros(grid.shape, bool)
        for xb in beside:
            near |= np.isclose(X, xb)
        err = np.where(near, 0.05, 0.001)
        var = np.full(grid.shape, 1e-4)
        ok = np.ones(grid.shape, bool)
        m = elevation_metrics(true + err, var, ok, grid, t, np.eye(4))
        m0 = elevation_metrics(true + err, var, ok, grid, t, np.eye(4), edge_margin_m=0.0)
        e = 1e-9  # float round-off of the cell sides
        straddle = (X - 0.025 < 1.0 - e) & (X + 0.025 > 1.0 + e)
        inside = {h: (X - h >= -1.0 - e) & (X + h <= 2.0 + e) & (np.abs(Y) + h <= 1.0 + e)
                  for h in (0.025, 0.030)}  # the square of half-side h lies on the terrain
        # Without a margin the cells beside the curb are scored; 5 mm moves them apart (and
        # the border cells within 5 mm of the terrain's boundary).
        assert m0.n_scored == int((inside[0.025] & ~straddle).sum())
        assert m0.n_scored_strict == m0.n_scored and m.n_scored_strict == m0.n_scored
        assert m.n_scored == int((inside[0.030] & ~straddle & ~near).sum())
        assert m.rmse_m == pytest.approx(0.001)
        assert m.rmse_strict_m == pytest.approx(m0.rmse_m)
        assert m.n_void == m0.n_void
    with pytest.raises(DatasetError):
        elevation_metrics(true, var, ok, grid, t, np.eye(4), edge_margin_m=0.05)


def test_elevation_metrics_score_a_sloped_face() -> None:
    t = make_terrain("slope", angle_deg=10.0)  # ramp from x = 1.5 to 4.5, rising along +x
    grid = _grid_for(2.0, -0.5, (40, 40))  # on the ramp only
    X, _ = grid.centres()
    true = t.height(np.stack([X, grid.centres()[1]], axis=-1))
    assert np.all(np.isfinite(true)) and np.ptp(true) > 0.15
    m = elevation_metrics(true + 0.003, np.full(grid.shape, 1e-4), np.ones(grid.shape, bool),
                          grid, t, np.eye(4))
    # A ramp is one plane: every cell is scored, none is an edge, the band is empty.
    assert m.n_edge == 0 and m.n_void == 0 and m.n_scored == 40 * 40
    assert not m.near_edge.any()
    assert m.rmse_m == pytest.approx(0.003, abs=1e-6)
    assert math.isnan(m.rmse_near_edge_m)


# ------------------------------------------------------------------------------ temporal


def test_mask_iou_in_a_common_frame() -> None:
    g0 = GridFrame((10, 10), 0.1, (0.0, 0.0))
    g1 = GridFrame((10, 10), 0.1, (0.3, 0.0))  # moved three cells along x
    m0 = np.zeros((10, 10), bool)
    m0[4:8, 2:6] = True  # global rows 4..7
    m1 = np.zeros((10, 10), bool)
    m1[1:5, 2:6] = True  # global rows 4..7 again
    assert mask_iou(m0, g0, m1, g1) == pytest.approx(1.0)
    m1b = np.zeros((10, 10), bool)
    m1b[2:6, 2:6] = True  # global rows 5..8: overlap 3 of 5 rows
    assert mask_iou(m0, g0, m1b, g1) == pytest.approx(12 / 20)
    far = GridFrame((10, 10), 0.1, (5.0, 0.0))
    assert math.isnan(mask_iou(m0, g0, m1, far))
    with pytest.raises(DatasetError):
        mask_iou(m0, g0, m1, GridFrame((10, 10), 0.2, (0.0, 0.0)))


def test_foothold_union_iou_and_jitter() -> None:
    g = GridFrame((40, 40), 0.05, (-1.0, -1.0))
    a = [_square(-0.5, -0.5, 0.5, 0.5, fid=1)]
    b = [_square(-0.5, -0.5, 0.5, 0.5, fid=1)]
    assert foothold_union_iou(a, b, g, g) == pytest.approx(1.0)
    assert np.allclose(boundary_jitter(a, b), 0.0)
    # Shifted by 0.1 m in x: centres sampled every 5 cm, 20 x 20 inside each, 18 shared columns.
    c = [_square(-0.4, -0.5, 0.6, 0.5, fid=1), _square(0.7, 0.7, 0.9, 0.9, fid=2)]
    iou = foothold_union_iou(a, [c[0]], g, g)
    assert iou == pytest.approx(18 / 22)
    j = boundary_jitter(a, c)
    assert j.shape == (1,)  # only id 1 is in both
    assert j[0] == pytest.approx(0.1, abs=1e-9)


def test_latency_stats() -> None:
    s = latency_stats(np.arange(1, 101) * 1e-3)
    assert s["median_ms"] == pytest.approx(50.5)
    assert s["max_ms"] == pytest.approx(100.0)
    assert s["p99_ms"] == pytest.approx(np.percentile(np.arange(1, 101), 99))
    assert math.isnan(latency_stats([])["median_ms"])


def test_coverage_keeps_the_margin_from_the_unobserved() -> None:
    """A 1 x 1 m observed window inside one face: targets are the cells 5 cm inside it."""
    t = Terrain([Box((0.0, 0.0), (4.0, 4.0), z_top_m=0.0)])
    grid = _grid_for(-1.0, -1.0, (40, 40))
    valid = np.zeros(grid.shape, bool)
    valid[10:30, 10:30] = True  # x, y in [-0.5, 0.5]
    fl = [_square(-0.45, -0.45, 0.45, 0.45)]
    c = coverage_metrics(fl, valid, grid, t, np.eye(4))
    assert c.n_target == 18 * 18 and c.recall == pytest.approx(1.0)
    loose = coverage_metrics(fl, valid, grid, t, np.eye(4), shrink_observed=False)
    assert loose.n_target == 20 * 20 and loose.recall == pytest.approx(18 * 18 / 400)


def test_coverage_losses_are_split_by_stage() -> None:
    """Targets lost as unsafe, outside the polygons, or inside a polygon but in no foothold."""
    from shapely.geometry import box

    t = Terrain([Box((0.0, 0.0), (4.0, 4.0), z_top_m=0.0)])
    grid = _grid_for(-1.0, -1.0, (40, 40))
    valid = np.ones(grid.shape, bool)
    X, Y = grid.centres()
    safe = X < 0.5  # cells with x >= 0.5 unsafe
    poly = box(-0.95, -0.95, 0.0, 0.95)  # the polygon stops at x = 0
    fl = [_square(-0.95, -0.95, -0.5, 0.95)]  # the foothold stops at x = -0.5
    c = coverage_metrics(fl, valid, grid, t, np.eye(4), safe=safe, polygons=[poly])
    inner = (np.abs(X) < 0.95) & (np.abs(Y) < 0.95)
    assert c.n_target == int(inner.sum()) == 38 * 38
    rows = lambda lo, hi: int((inner & (X > lo) & (X < hi)).sum())  # noqa: E731
    assert c.n_covered == rows(-0.95, -0.5)
    assert c.n_missed_in_polygons == rows(-0.5, 0.0)
    assert c.n_missed_outside_polygons == rows(0.0, 0.5)
    assert c.n_missed_unsafe == rows(0.5, 0.95)
    assert (c.n_covered + c.n_missed_in_polygons + c.n_missed_outside_polygons
            + c.n_missed_unsafe) == c.n_target
    plain = coverage_metrics(fl, valid, grid, t, np.eye(4))
    assert plain.n_missed_unsafe == -1 and plain.recall == c.recall
