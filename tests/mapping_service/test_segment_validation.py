"""Validation on elevation images nobody on this project made (``../shared/data``).

terrain.png (convex_plane_decomposition's test course, 0.04 m/px, 1.25 m full
grey) and the ocs2 demo terrains (0.04 m/px, upstream scale 0.35 m) are
segmented with the default configuration and checked against the images
themselves:

* Treads: the image has +-1..2 grey levels of noise, so a tread (stair
  tread, block or stone top, ground) is a 4-connected component of cells
  whose 3x3 neighbourhood spans at most 3 grey levels, of at least 0.1 m^2.
  A tread *fits* when its usable part (cells farther than the margin, the
  simplification tolerance and the one-cell edge band from its edge) has at
  least the paper's 0.1 m^2 piece filter: smaller ones cannot pass
  that filter after the 5 cm margin; they are counted and reported. Every
  fitting tread must appear: footholds cover its cells with their planes
  within 2 cm of the image height (median over the covered cells).
* No foothold straddles a height jump: no two 4-neighbouring cells whose
  centres both lie in one foothold differ by more than 5 cm in the image.

Counts and runtimes are logged (``-o log_cli=true`` shows them).
"""

from __future__ import annotations

import logging
import pathlib
import time

import cv2
import numpy as np
import pytest
from matplotlib.path import Path

from mapping_service.elevation_image import load_height_grid
from mapping_service.terrain_segmentation import TerrainSegmentationConfig, segment_terrain

log = logging.getLogger(__name__)

pytestmark = pytest.mark.validation

RES = 0.04
#: A tread must appear when its usable area is at least this many times the
#: paper's 0.1 m^2 piece filter.
USABLE_FACTOR = 1.0


def _treads(img: np.ndarray, res: float) -> list[np.ndarray]:
    k = np.ones((3, 3), np.uint8)
    rng = cv2.dilate(img, k, borderType=cv2.BORDER_REPLICATE).astype(int) - \
        cv2.erode(img, k, borderType=cv2.BORDER_REPLICATE).astype(int)
    flat = (rng <= 3).astype(np.uint8)
    n, lab, st, _ = cv2.connectedComponentsWithStats(flat, connectivity=4)
    return [lab == q for q in range(1, n) if st[q, cv2.CC_STAT_AREA] * res * res >= 0.1]


def _evaluate(path: pathlib.Path, scale: float) -> dict[str, float]:
    grid = load_height_grid(path, RES, scale)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    img = img[..., 0] if img.ndim == 3 else img
    cfg = TerrainSegmentationConfig()
    t0 = time.perf_counter()
    res = segment_terrain(grid, cfg)
    runtime = time.perf_counter() - t0
    h = grid.heights
    x, y = grid.geometry.cell_centers()
    pts = np.c_[x.ravel(), y.ravel()]
    err = np.full(h.size, np.inf)  # best |plane - image| over footholds covering each cell
    straddles = 0
    for f in res.footholds:
        inside = Path(f.vertices[:, :2]).contains_points(pts)
        if not inside.any():
            continue
        e = np.abs(f.height_at(pts[inside]) - h.ravel()[inside])
        err[inside] = np.minimum(err[inside], e)
        m = inside.reshape(h.shape)
        jr = (np.abs(np.diff(h, axis=0)) > 0.05) & m[1:] & m[:-1]
        jc = (np.abs(np.diff(h, axis=1)) > 0.05) & m[:, 1:] & m[:, :-1]
        straddles += bool(jr.any() or jc.any())
    err = err.reshape(h.shape)
    # Usable part of a tread: farther than the margin, the simplification
    # tolerance and the one-cell edge band (the step test marks the cells on
    # both sides of a jump) from its edge.
    reach = cfg.regions.margin_m + cfg.regions.simplify_tolerance_cells * RES + \
        (cfg.steppability.window_cells // 2) * RES
    n_fit = n_narrow = n_found = 0
    missing = []
    for tread in _treads(img, RES):
        dist = cv2.distanceTransform(np.pad(tread.astype(np.uint8), 1), cv2.DIST_L2,
                                     cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
        core = (dist - 0.5) * RES >= reach
        if core.sum() * RES * RES < USABLE_FACTOR * cfg.decomposition.min_piece_area_m2:
            n_narrow += 1
            continue
        n_fit += 1
        covered = np.isfinite(err) & tread
        if covered.any() and np.median(err[covered]) <= 0.02:
            n_found += 1
        else:
            ii, jj = np.nonzero(tread)
            missing.append((int(ii.mean()), int(jj.mean()), int(tread.sum())))
    out = dict(footholds=len(res.footholds), regions=len(res.regions), runtime_s=runtime,
               treads_fit=n_fit, treads_narrow=n_narrow, treads_found=n_found,
               straddles=straddles, missing=missing)
    log.info("%s: %s", path.name, out)
    return out


def test_terrain_png(validation_data: pathlib.Path) -> None:
    out = _evaluate(validation_data / "elevation_images" / "terrain.png", 1.25)
    assert out["treads_fit"] >= 20
    assert out["treads_found"] == out["treads_fit"], out["missing"]
    assert out["straddles"] == 0


@pytest.mark.parametrize("name", ["step.png", "gaps.png", "side_gap.png", "hurdles.png",
                                  "stepping_stones.png", "demo_terrain.png"])
def test_ocs2_terrains(validation_data: pathlib.Path, name: str) -> None:
    out = _evaluate(validation_data / "ocs2_terrains" / name, 0.35)
    assert out["footholds"] >= 1
    assert out["treads_found"] == out["treads_fit"], out["missing"]
    assert out["straddles"] == 0
