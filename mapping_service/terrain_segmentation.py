"""The whole segmentation stage: height grid -> convex footholds in the map frame.

``filters -> steppability -> regions (polygons with holes, margin) ->
ACD -> area filter -> whittling -> ConvexFoothold`` (ARCHITECTURE data flow),
with ids that persist across frames (:class:`FootholdTracker`) and the
previous frame's safe mask for hysteresis. :func:`segment_terrain` is the
pure function; :class:`TerrainSegmenter` holds the state between frames.

Examples
--------
>>> from mapping_service.elevation_image import HeightGrid
>>> grid = HeightGrid.from_array(np.zeros((60, 60)), resolution_m=0.04)
>>> res = segment_terrain(grid)
>>> len(res.footholds), round(res.footholds[0].area_m2, 2)
(1, 5.11)
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon

from foothold_api.messages import ConvexFoothold
from mapping_service.decomposition import (
    DecompositionConfig,
    FootholdTracker,
    TrackingConfig,
    decompose_polygon_detailed,
    make_footholds,
)
from mapping_service.elevation_image import GridGeometry, HeightGrid
from mapping_service.filters import FilterConfig, FilteredHeights, apply_filters
from mapping_service.segmentation import (
    PlanarRegion,
    RegionCache,
    RegionConfig,
    Steppability,
    SteppabilityConfig,
    extract_regions,
    shift_mask,
    steppability,
)

__all__ = [
    "TerrainSegmentationConfig",
    "SegmentationResult",
    "segment_terrain",
    "TerrainSegmenter",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TerrainSegmentationConfig:
    """Configuration of every segmentation stage (section ``segmentation``)."""

    filters: FilterConfig = field(default_factory=FilterConfig)
    steppability: SteppabilityConfig = field(default_factory=SteppabilityConfig)
    regions: RegionConfig = field(default_factory=RegionConfig)
    decomposition: DecompositionConfig = field(default_factory=DecompositionConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)


@dataclass(frozen=True, eq=False)
class SegmentationResult:
    """Footholds and every intermediate product of one frame.

    Attributes
    ----------
    footholds : list of ConvexFoothold
        Map frame (odom), ids from the tracker (or 1..n without one).
    filtered : FilteredHeights
    classification : Steppability
        ``classification.safe`` is the safe mask.
    labels : (H, W) int32
        Connected-component labels of the safe mask.
    regions : list of PlanarRegion
        Polygons with holes after the margin, with their planes.
    piece_rings : list of list of (n, 2) arrays
        ACD pieces kept per region, as CCW rings (``pieces`` gives Polygons).
    convex : list of list of (k, 2) arrays
        Whittled polygons per region (the footholds' xy, in order).
    raw_not_contained : int
        Pieces whose raw whittling left the piece (repaired).
    """

    footholds: list[ConvexFoothold]
    filtered: FilteredHeights
    classification: Steppability
    labels: np.ndarray
    regions: list[PlanarRegion]
    piece_rings: list[list[np.ndarray | Polygon]]
    convex: list[list[np.ndarray]]
    raw_not_contained: int

    @functools.cached_property
    def pieces(self) -> list[list[Polygon]]:
        """ACD pieces kept per region, as shapely Polygons (built on first use)."""
        return [[p if isinstance(p, Polygon) else Polygon(p) for p in rs]
                for rs in self.piece_rings]

    @property
    def safe(self) -> np.ndarray:
        """(H, W) bool safe mask."""
        return self.classification.safe


def segment_terrain(
    grid: HeightGrid,
    config: TerrainSegmentationConfig | None = None,
    previous_safe: np.ndarray | None = None,
    tracker: FootholdTracker | None = None,
    cache: RegionCache | None = None,
) -> SegmentationResult:
    """Segment a height grid into convex footholds.

    Parameters
    ----------
    grid : HeightGrid
        Heights (NaN = unobserved) and the map-frame geometry.
    config : TerrainSegmentationConfig, optional
    previous_safe : (H, W) bool, optional
        The previous safe mask on this grid, for hysteresis.
    tracker : FootholdTracker, optional
        Assigns persistent ids; without one ids are 1..n in output order.
    cache : RegionCache, optional
        Reuses the polygons and decompositions of cell sets unchanged since
        the previous call with this cache (same output, less work).

    Returns
    -------
    SegmentationResult

    Raises
    ------
    ValueError
        When no cell is observed.
    """
    cfg = config or TerrainSegmentationConfig()
    filt = apply_filters(grid.heights, cfg.filters)
    step_h = filt.filled if cfg.steppability.step_test_on == "filled" else filt.denoised
    cls = steppability(filt.smoothed, step_h, filt.valid, grid.geometry.resolution_m,
                       cfg.steppability, previous_safe)
    # The stacked normals are only needed for a planar split: built on demand.
    if cache is not None:
        cache.begin_frame(grid.geometry, (cfg.regions, cfg.decomposition))
    regs = extract_regions(cls.safe, filt.denoised, grid.geometry, cfg.regions,
                           lambda: cls.normal_uv, cache)
    polys: list[np.ndarray] = []
    planes: list[tuple[np.ndarray, float]] = []
    pieces: list[list[np.ndarray | Polygon]] = []
    convex: list[list[np.ndarray]] = []
    raw_bad = 0
    for reg in regs.regions:
        d = cache.get_decomposed(reg.polygon) if cache is not None else None
        if d is None:
            # Region polygons are GEOS buffer output: valid by construction.
            d = decompose_polygon_detailed(reg.polygon, cfg.decomposition, trusted=True)
            if cache is not None:
                cache.put_decomposed(reg.polygon, d)
        pieces.append(d.piece_rings)
        convex.append(d.convex)
        raw_bad += d.raw_not_contained
        for v in d.convex:
            polys.append(v)
            planes.append((reg.normal, reg.offset))
    ids = tracker.assign(polys, planes) if tracker is not None else list(range(1, len(polys) + 1))
    footholds = make_footholds(polys, planes, ids)
    return SegmentationResult(footholds, filt, cls, regs.labels, regs.regions, pieces, convex,
                              raw_bad)


class TerrainSegmenter:
    """Frame-to-frame segmentation: keeps the previous safe mask and the id tracker.

    The previous mask is moved onto the new grid when both grids share
    resolution and axes and their origins differ by whole cells (a
    recentred robot-centric map); otherwise hysteresis is skipped for that
    frame. Cell sets unchanged since the previous frame (same cells, same
    grid) reuse their polygons and decompositions (:class:`RegionCache`,
    ``cache``; the output is the same as without it).
    """

    def __init__(self, config: TerrainSegmentationConfig | None = None) -> None:
        self.config = config or TerrainSegmentationConfig()
        self.tracker = FootholdTracker(self.config.tracking)
        self.cache: RegionCache | None = RegionCache()
        self._prev_safe: np.ndarray | None = None
        self._prev_geom: GridGeometry | None = None

    def reset(self) -> None:
        """Forget the previous frame."""
        self.tracker.reset()
        if self.cache is not None:
            self.cache.clear()
        self._prev_safe = None
        self._prev_geom = None

    def _previous_on(self, geom: GridGeometry) -> np.ndarray | None:
        pg, pm = self._prev_geom, self._prev_safe
        if pg is None or pm is None:
            return None
        if (pg.shape != geom.shape or pg.resolution_m != geom.resolution_m
                or pg.row_axis != geom.row_axis or pg.col_axis != geom.col_axis):
            return None
        # Index of the old origin on the new grid.
        d = geom.xy_to_index(np.asarray([pg.origin_xy]))[0]
        di, dj = np.round(d).astype(int)
        if np.abs(d - (di, dj)).max() > 1e-6:
            return None
        return shift_mask(pm, int(di), int(dj))

    def process(self, grid: HeightGrid) -> SegmentationResult:
        """Segment one frame (see :func:`segment_terrain`)."""
        prev = self._previous_on(grid.geometry)
        res = segment_terrain(grid, self.config, prev, self.tracker, self.cache)
        self._prev_safe = res.safe.copy()
        self._prev_geom = grid.geometry
        return res
