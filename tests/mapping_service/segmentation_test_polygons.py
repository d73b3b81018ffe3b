"""Random test polygons shared by the decomposition tests (seeded generators only)."""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon, box


def star_polygon(rng: np.random.Generator, n: int, r_min: float = 0.3,
                 r_max: float = 1.0, scale: float = 1.0) -> Polygon:
    """Random star-shaped simple polygon with n corners around the origin."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(r_min, r_max, n) * scale
    return Polygon(np.c_[r * np.cos(ang), r * np.sin(ang)])


def blocky_region(rng: np.random.Generator, n_boxes: int = 6, n_holes: int = 2,
                  size_m: float = 3.0) -> Polygon:
    """Union of random boxes minus random small boxes: a polygon with holes like a safe region."""
    parts = []
    for _ in range(n_boxes):
        x, y = rng.uniform(0, size_m, 2)
        w, h = rng.uniform(0.4, 1.5, 2)
        parts.append(box(x, y, x + w, y + h))
    geom = shapely.union_all(parts)
    for _ in range(n_holes):
        x, y = rng.uniform(0.2, size_m, 2)
        w, h = rng.uniform(0.1, 0.4, 2)
        geom = geom.difference(box(x, y, x + w, y + h))
    polys = [g for g in shapely.get_parts(geom) if isinstance(g, Polygon)]
    return max(polys, key=lambda p: p.area)


def is_convex_ccw(v: np.ndarray, tol: float = 1e-9) -> bool:
    """All turns of the ring v (k, 2) are left turns (or straight)."""
    e1 = v - np.roll(v, 1, axis=0)
    e2 = np.roll(v, -1, axis=0) - v
    cr = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    scale = float(np.ptp(v, axis=0).max()) ** 2
    return bool(np.all(cr >= -tol * scale))
