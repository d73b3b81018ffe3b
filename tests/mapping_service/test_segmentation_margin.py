"""The margin shrink of region outlines on the exact cell lattice (``_margin_buffer``)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

import mapping_service.segmentation as seg
from foothold_api.errors import ConfigError
from mapping_service.elevation_image import GridGeometry

RES = 0.025
# The bench maps' origin: its xy are not on a binary grid, so index_to_xy rounds.
ORIGIN = (-1.3875000000000002, -2.0375)
KW = {"join_style": "mitre", "mitre_limit": 2.0}
GEOMETRIES = [
    GridGeometry((160, 160), RES, ORIGIN, (1.0, 0.0), (0.0, 1.0)),
    GridGeometry((160, 160), RES, ORIGIN),  # the default axes (-x, -y)
    GridGeometry((160, 160), RES, (0.3141, -0.2718), (0.0, 1.0), (-1.0, 0.0)),
]


def _cells_polygon(geometry: GridGeometry, box: tuple[int, int, int, int],
                   holes: list[tuple[int, int, int, int]]) -> Polygon:
    """Union of the cells in a box (rows i0..i1-1, cols j0..j1-1) minus hole boxes."""
    def ring(i0, i1, j0, j1):
        ij = np.array([[i0, j0], [i1, j0], [i1, j1], [i0, j1]], float) - 0.5
        return geometry.index_to_xy(ij)

    return shapely.make_valid(Polygon(ring(*box), [ring(*h) for h in holes]))


def _traced_outlines(rng: np.random.Generator, geometry: GridGeometry) -> np.ndarray:
    """Simplified traced outlines of random blocks with random pits (many holes)."""
    n = geometry.shape[0]
    safe = np.zeros((n, n), bool)
    for _ in range(6):
        i, j = rng.integers(0, n - 50, 2)
        a, b = rng.integers(20, 50, 2)
        safe[i:i + a, j:j + b] = True
    safe &= rng.random((n, n)) > 0.03  # isolated unsafe cells: holes
    outlines = []
    n_lab, lab, st, _ = seg.cv2.connectedComponentsWithStats(safe.view(np.uint8), connectivity=4)
    for k in range(1, n_lab):
        x0, y0, w, h = st[k, :4]
        comp = seg._break_diagonal_contacts(lab[y0:y0 + h, x0:x0 + w] == k)
        out = seg._component_outline(comp, int(y0), int(x0), geometry, contact_free=True)
        if out is not None and out.area > 0.01:
            outlines.append(out)
    simple = shapely.simplify(np.array(outlines, dtype=object), 0.5 * RES,
                              preserve_topology=True)
    assert max(shapely.get_num_interior_rings(simple)) >= 10
    return simple


@pytest.mark.parametrize("gi", range(len(GEOMETRIES)))
def test_lattice_shrink_of_a_block_with_a_hole_is_the_analytic_erosion(gi: int) -> None:
    """A 40 x 30 cell block with a 4 x 4 cell hole shrunk by d: the outer rectangle
    loses d on every side and the hole grows by d with square (mitred, ratio
    sqrt 2 < 2) corners, so the area is (W - 2d)(H - 2d) - (s + 2d)^2 exactly."""
    geometry = GEOMETRIES[gi]
    poly = _cells_polygon(geometry, (20, 60, 30, 60), [(35, 39, 40, 44)])
    d = 0.0625
    exact = (40 * RES - 2 * d) * (30 * RES - 2 * d) - (4 * RES + 2 * d) ** 2
    for min_holes in (0, 10**6):
        out = seg._margin_buffer(np.array([poly], dtype=object), d, geometry, min_holes)[0]
        assert out.geom_type == "Polygon" and out.is_valid
        assert len(out.interiors) == 1
        assert out.area == pytest.approx(exact, rel=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_lattice_shrink_is_the_map_frame_shrink_up_to_rounding(seed: int) -> None:
    """Traced outlines with many holes on three grids (two signed-permutation axes):
    the lattice result and GEOS's map-frame buffer cover the same region to
    rounding (symmetric difference below 1e-9 of a cell), part for part; the map
    frame's rounding can leave slivers of ~1e-16 m^2 where a strip exactly two
    margins wide erodes to a line (extract_regions drops them by area)."""
    rng = np.random.default_rng(seed)
    geometry = GEOMETRIES[seed % len(GEOMETRIES)]
    simple = _traced_outlines(rng, geometry)
    d = 0.05 + 0.5 * RES
    lattice = seg._margin_buffer(simple, d, geometry, 0)
    mapped = shapely.buffer(simple, -d, **KW)
    for a, b in zip(lattice.tolist(), mapped.tolist(), strict=True):
        assert a.is_valid
        def parts(g):
            return [q for q in shapely.get_parts(g).tolist() if q.area > 1e-9 * RES * RES]

        assert len(parts(a)) == len(parts(b))
        assert shapely.symmetric_difference(a, b).area <= 1e-9 * RES * RES
        assert abs(a.area - b.area) <= 1e-9 * RES * RES


def test_only_outlines_with_enough_holes_take_the_lattice_path() -> None:
    """Outlines under min_holes get exactly GEOS's map-frame buffer; the others the
    lattice one (the same region)."""
    geometry = GEOMETRIES[0]
    few = _cells_polygon(geometry, (10, 40, 10, 40), [(20, 22, 20, 22)])
    many = _cells_polygon(geometry, (50, 110, 50, 110),
                          [(55 + 6 * k, 57 + 6 * k, 60, 62) for k in range(8)])
    arr = np.array([few, many], dtype=object)
    d = 0.0625
    out = seg._margin_buffer(arr, d, geometry, min_holes=5)
    assert shapely.equals_exact(out[0], shapely.buffer(few, -d, **KW), 0.0)
    lattice = seg._margin_buffer(np.array([many], dtype=object), d, geometry, 0)[0]
    assert shapely.equals_exact(out[1], lattice, 0.0)
    assert shapely.symmetric_difference(out[1], shapely.buffer(many, -d, **KW)).area \
        <= 1e-9 * RES * RES


def test_an_outline_off_the_lattice_is_buffered_in_the_map_frame() -> None:
    """A vertex a third of a cell off the lattice: every outline falls back to the
    map-frame buffer (identical to shapely's)."""
    geometry = GEOMETRIES[0]
    on = _cells_polygon(geometry, (10, 40, 10, 40), [(20, 22, 20, 22)])
    xy = np.asarray(on.exterior.coords)
    xy[1, 0] += RES / 3.0
    xy[-1] = xy[0]
    off = Polygon(xy, [np.asarray(r.coords) for r in on.interiors])
    arr = np.array([on, off], dtype=object)
    out = seg._margin_buffer(arr, 0.0625, geometry, 0)
    ref = shapely.buffer(arr, -0.0625, **KW)
    for a, b in zip(out.tolist(), ref.tolist(), strict=True):
        assert shapely.equals_exact(a, b, 0.0)


def test_extract_regions_on_the_lattice_gives_the_same_regions() -> None:
    """extract_regions with lattice_margin_min_holes 0, 30 (default) and with the
    map-frame buffer everywhere: the same labels and planes, and per component
    the same region up to pieces below the area filter. Such a piece can differ:
    where a strip exactly two margins wide joins it to a large part, the exact
    lattice erodes the strip to a line (the piece is separate and filtered out),
    while the map frame's rounding can leave a ~1e-16 m wide sliver joining it
    to the large part (one polygon that passes the filter)."""
    from shapely.ops import unary_union

    rng = np.random.default_rng(11)
    n = 160
    geometry = GEOMETRIES[0]
    safe = np.zeros((n, n), bool)
    safe[10:90, 10:150] = True
    safe[100:150, 20:140] = True
    safe &= rng.random((n, n)) > 0.02
    heights = np.where(np.arange(n)[:, None] < 95, 0.0, 0.15) + np.zeros((n, n))
    base = seg.RegionConfig()
    ref = seg.extract_regions(safe, heights, geometry,
                              seg.RegionConfig(lattice_margin_min_holes=10**9))
    assert max(len(r.outline.interiors) for r in ref.regions) >= base.lattice_margin_min_holes
    for min_holes in (0, base.lattice_margin_min_holes):
        out = seg.extract_regions(safe, heights, geometry,
                                  seg.RegionConfig(lattice_margin_min_holes=min_holes))
        np.testing.assert_array_equal(out.labels, ref.labels)
        labels = sorted({r.label for r in ref.regions})
        assert sorted({r.label for r in out.regions}) == labels and len(labels) >= 2
        for lab in labels:
            ra = [r for r in out.regions if r.label == lab]
            rb = [r for r in ref.regions if r.label == lab]
            np.testing.assert_array_equal(ra[0].normal, rb[0].normal)
            assert all(shapely.is_ccw(r.polygon.exterior) for r in ra)
            sym = shapely.symmetric_difference(unary_union([r.polygon for r in ra]),
                                               unary_union([r.polygon for r in rb]))
            big = [q for q in shapely.get_parts(sym).tolist() if q.area > 1e-9 * RES * RES]
            assert all(q.area < base.min_area_m2 for q in big)
            assert sum(q.area for q in big) <= 1e-3 * sum(r.polygon.area for r in rb)


def test_negative_lattice_hole_count_is_rejected() -> None:
    with pytest.raises(ConfigError, match="lattice_margin_min_holes"):
        seg.RegionConfig(lattice_margin_min_holes=-1)
