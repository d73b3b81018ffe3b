"""Terrain ground truth: terrains made of boxes and ramps, as pure geometry.

A :class:`Terrain` is a list of solid primitives - :class:`Box` (flat top)
and :class:`Ramp` (a box whose top is one tilted plane) - standing on an
optional infinite ground plane. Everything later in the project is judged
against it: heights, steppable faces and footholds are exact, with no
sampling. PyBullet worlds (``sim.world``) are built from the same primitives,
so the simulated geometry *is* this ground truth.

Conventions
-----------
- SI units, x forward, y left, z up; the terrain lives in the true world
  frame (the simulator's frame; ``odom`` equals it when the estimate has not
  drifted).
- The footprints (xy projections) of the primitives must not overlap (edges
  may touch). So each primitive's top face is fully visible from above and
  is an exact convex steppable face. Construction checks this.
- :meth:`Terrain.height` is the highest top surface at ``(x, y)``: on a
  shared edge the higher face wins. Outside every footprint it is the ground
  plane height ``ground_height_m``, or NaN when the terrain has no ground
  (``ground_height_m=None``: a void, such as the gaps between stepping
  stones or the space beyond a finite course).
- The ground plane is *not* listed in :meth:`Terrain.faces` (it is unbounded
  and its visible part is not convex). The built-in generators therefore
  cover their whole walkable area with explicit primitives and use no ground
  plane unless asked (``ground_height_m=...``).
- Face ids equal the index of their primitive in :attr:`Terrain.primitives`
  and so are stable for a given terrain; the footholds of
  :meth:`Terrain.footholds_in_window` carry them as ``foothold_id``.

Built-in terrains (:func:`make_terrain`): ``"flat"``, ``"curb"``,
``"stairs"``, ``"stepping_stones"``, ``"slope"``, ``"random"``. Every course
runs along +x, starts with a flat run-in around the origin at height 0 (the
robot starts at ``(0, 0)``), is centred on ``y = 0`` and ends with an 8 m
run-out (by default), so a 20 s walk at 0.4 m/s stays on the course.

Examples
--------
>>> t = make_terrain("stairs", rise_m=0.15, tread_m=0.5, n_steps=3, direction="up")
>>> [round(float(h), 3) for h in t.height([[0.0, 0.0], [1.6, 0.0], [2.6, 0.0]])]
[0.0, 0.15, 0.45]
>>> t2 = Terrain.from_json(t.to_json())
>>> t2 == t
True
>>> f = t.footholds_in_window((1.75, 0.0), 0.5)
>>> sorted(round(x.area_m2, 3) for x in f)
[0.25, 0.25, 0.5]
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from foothold_api.config import (
    check_choice,
    check_nonnegative,
    check_positive,
    from_mapping,
    to_dict,
)
from foothold_api.errors import ConfigError, FootholdsError
from foothold_api.messages import ConvexFoothold

__all__ = [
    "TerrainError",
    "Box",
    "Ramp",
    "Primitive",
    "Face",
    "Terrain",
    "make_terrain",
    "TERRAIN_NAMES",
    "FlatParams",
    "CurbParams",
    "StairsParams",
    "SteppingStonesParams",
    "SlopeParams",
    "RandomParams",
    "clip_convex_polygon",
]

log = logging.getLogger(__name__)

JSON_FORMAT = "footholds.terrain"
JSON_VERSION = 1
#: Footprints overlapping by more than this area (m^2) are rejected.
_OVERLAP_TOL_M2 = 1e-9
#: Points this close (m) to a footprint edge count as inside (for heights).
_EDGE_TOL_M = 1e-12

Direction = Literal["up", "down", "up_down"]


class TerrainError(FootholdsError, ValueError):
    """A terrain description is invalid (overlapping footprints, bad sizes, bad JSON)."""


def _finite(owner: str, name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"{owner}.{name}: expected a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise TerrainError(f"{owner}.{name}: must be finite, got {value!r}")
    return v


def _pair(owner: str, name: str, value: Any) -> tuple[float, float]:
    try:
        a, b = value
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"{owner}.{name}: expected two numbers, got {value!r}") from exc
    return (_finite(owner, name, a), _finite(owner, name, b))


@dataclass(frozen=True)
class _Footprint:
    """Rectangle footprint shared by boxes and ramps: centre, size, yaw."""

    center_xy: tuple[float, float]
    size_xy: tuple[float, float]
    yaw_rad: float = 0.0

    def _check_footprint(self, owner: str) -> None:
        object.__setattr__(self, "center_xy", _pair(owner, "center_xy", self.center_xy))
        object.__setattr__(self, "size_xy", _pair(owner, "size_xy", self.size_xy))
        object.__setattr__(self, "yaw_rad", _finite(owner, "yaw_rad", self.yaw_rad))
        if min(self.size_xy) <= 0:
            raise TerrainError(f"{owner}.size_xy: sizes must be > 0, got {self.size_xy}")

    @property
    def rotation_2d(self) -> np.ndarray:
        """(2, 2) rotation from the primitive's local xy axes to world xy."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s], [s, c]])

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """World xy (..., 2) to local coordinates (..., 2) of the footprint."""
        return (np.asarray(xy, np.float64) - np.asarray(self.center_xy)) @ self.rotation_2d

    def footprint_xy(self) -> np.ndarray:
        """(4, 2) footprint corners, counter-clockwise, in world xy."""
        hx, hy = 0.5 * self.size_xy[0], 0.5 * self.size_xy[1]
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        return local @ self.rotation_2d.T + np.asarray(self.center_xy)

    def inside_xy(self, xy: np.ndarray, tol: float = _EDGE_TOL_M) -> np.ndarray:
        """Whether world points (..., 2) are inside the footprint (edges included)."""
        loc = self.to_local(xy)
        return (np.abs(loc[..., 0]) <= 0.5 * self.size_xy[0] + tol) & (
            np.abs(loc[..., 1]) <= 0.5 * self.size_xy[1] + tol
        )


@dataclass(frozen=True)
class Box(_Footprint):
    """A solid box with a horizontal top face.

    Parameters
    ----------
    center_xy : (2,) floats
        Footprint centre, metres.
    size_xy : (2,) floats
        Footprint size along the box's own x and y axes, metres (> 0).
    yaw_rad : float
        Rotation of the footprint about z, radians.
    z_top_m, z_bottom_m : float
        Heights of the top and bottom faces (``z_top_m > z_bottom_m``).
    """

    z_top_m: float = 0.0
    z_bottom_m: float = -0.2

    def __post_init__(self) -> None:
        self._check_footprint("Box")
        object.__setattr__(self, "z_top_m", _finite("Box", "z_top_m", self.z_top_m))
        object.__setattr__(self, "z_bottom_m", _finite("Box", "z_bottom_m", self.z_bottom_m))
        if not self.z_top_m > self.z_bottom_m:
            raise TerrainError(f"Box: z_top_m {self.z_top_m} must exceed z_bottom_m "
                               f"{self.z_bottom_m}")

    def top_plane(self) -> tuple[np.ndarray, float]:
        """Unit normal (3,) and offset ``b`` of the top face (``n . p = b``)."""
        return np.array([0.0, 0.0, 1.0]), self.z_top_m

    def top_height_local(self, local_xy: np.ndarray) -> np.ndarray:
        """Top height at local coordinates (..., 2)."""
        return np.full(np.shape(local_xy)[:-1], self.z_top_m)

    def vertices(self) -> np.ndarray:
        """(8, 3) corners: the 4 bottom corners then the 4 top corners (CCW from above)."""
        fp = self.footprint_xy()
        bot = np.column_stack([fp, np.full(4, self.z_bottom_m)])
        top = np.column_stack([fp, np.full(4, self.z_top_m)])
        return np.vstack([bot, top])

    def to_dict(self) -> dict[str, Any]:
        return {"type": "box", "center_xy": list(self.center_xy), "size_xy": list(self.size_xy),
                "yaw_rad": self.yaw_rad, "z_top_m": self.z_top_m, "z_bottom_m": self.z_bottom_m}


@dataclass(frozen=True)
class Ramp(_Footprint):
    """A solid whose top face is one plane rising along the ramp's own x axis.

    The top height is ``z_start_m`` at local ``x = -size_x / 2`` and
    ``z_end_m`` at ``x = +size_x / 2``, linear in between and constant across
    the ramp's y axis. The sides are vertical and the bottom is flat at
    ``z_bottom_m`` (below both ends).

    Parameters
    ----------
    center_xy, size_xy, yaw_rad
        As for :class:`Box`.
    z_start_m, z_end_m : float
        Top height at the start (local -x) and end (local +x) edges, metres.
    z_bottom_m : float
        Bottom height, metres (``< min(z_start_m, z_end_m)``).
    """

    z_start_m: float = 0.0
    z_end_m: float = 0.0
    z_bottom_m: float = -0.2

    def __post_init__(self) -> None:
        self._check_footprint("Ramp")
        for name in ("z_start_m", "z_end_m", "z_bottom_m"):
            object.__setattr__(self, name, _finite("Ramp", name, getattr(self, name)))
        if not min(self.z_start_m, self.z_end_m) > self.z_bottom_m:
            raise TerrainError("Ramp: z_bottom_m must be below both ends of the top face")

    @property
    def z_top_m(self) -> float:
        """Highest point of the top face."""
        return max(self.z_start_m, self.z_end_m)

    @property
    def slope(self) -> float:
        """dz/dx along the ramp's own x axis (rise over run)."""
        return (self.z_end_m - self.z_start_m) / self.size_xy[0]

    def top_plane(self) -> tuple[np.ndarray, float]:
        """Unit normal (3,) with positive z and offset ``b`` of the top face."""
        gx, gy = self.rotation_2d @ np.array([self.slope, 0.0])
        n = np.array([-gx, -gy, 1.0])
        n /= np.linalg.norm(n)
        z_c = 0.5 * (self.z_start_m + self.z_end_m)
        p = np.array([self.center_xy[0], self.center_xy[1], z_c])
        return n, float(n @ p)

    def top_height_local(self, local_xy: np.ndarray) -> np.ndarray:
        """Top height at local coordinates (..., 2)."""
        u = np.asarray(local_xy)[..., 0]
        return self.z_start_m + (u + 0.5 * self.size_xy[0]) * self.slope

    def vertices(self) -> np.ndarray:
        """(8, 3) corners: the 4 bottom corners then the 4 top corners (CCW from above)."""
        fp = self.footprint_xy()
        top_z = self.top_height_local(self.to_local(fp))
        bot = np.column_stack([fp, np.full(4, self.z_bottom_m)])
        return np.vstack([bot, np.column_stack([fp, top_z])])

    def to_dict(self) -> dict[str, Any]:
        return {"type": "ramp", "center_xy": list(self.center_xy), "size_xy": list(self.size_xy),
                "yaw_rad": self.yaw_rad, "z_start_m": self.z_start_m, "z_end_m": self.z_end_m,
                "z_bottom_m": self.z_bottom_m}


Primitive = Box | Ramp

#: Triangles (indices into ``vertices()``) of the closed surface of a box or
#: ramp, counter-clockwise seen from outside: bottom, top, then the 4 sides.
PRISM_TRIANGLES: tuple[tuple[int, int, int], ...] = (
    (0, 2, 1), (0, 3, 2),
    (4, 5, 6), (4, 6, 7),
    (0, 1, 5), (0, 5, 4),
    (1, 2, 6), (1, 6, 5),
    (2, 3, 7), (2, 7, 6),
    (3, 0, 4), (3, 4, 7),
)


@dataclass(frozen=True, eq=False)
class Face:
    """An exact steppable top face: a convex polygon on a plane.

    Parameters
    ----------
    face_id : int
        Index of the primitive the face belongs to (stable per terrain).
    vertices_xy : (k, 2) array
        Corners, counter-clockwise seen from above, metres.
    normal : (3,) array
        Unit plane normal with positive z.
    offset : float
        Plane offset ``b``: ``normal . p = b`` on the face, metres.
    """

    face_id: int
    vertices_xy: np.ndarray
    normal: np.ndarray
    offset: float

    def height_at(self, xy: npt.ArrayLike) -> np.ndarray:
        """Plane height at ``xy`` (..., 2)."""
        p = np.asarray(xy, np.float64)
        return (self.offset - p @ self.normal[:2]) / self.normal[2]

    @property
    def vertices(self) -> np.ndarray:
        """(k, 3) corners on the plane."""
        return np.column_stack([self.vertices_xy, self.height_at(self.vertices_xy)])

    @property
    def area_m2(self) -> float:
        """Area of the xy projection, m^2."""
        return polygon_area(self.vertices_xy)

    def to_foothold(self) -> ConvexFoothold:
        """The face as a :class:`foothold_api.ConvexFoothold` (id = ``face_id``)."""
        return ConvexFoothold.from_polygon(self.vertices_xy, self.normal, self.offset,
                                           foothold_id=self.face_id)


def polygon_area(xy: np.ndarray) -> float:
    """Signed area (positive for counter-clockwise) of a polygon (k, 2)."""
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def clip_convex_polygon(poly_xy: npt.ArrayLike, lo: npt.ArrayLike, hi: npt.ArrayLike
                        ) -> np.ndarray:
    """Clip a convex counter-clockwise polygon to the axis-aligned box ``[lo, hi]``.

    Sutherland-Hodgman against the four box edges.

    Parameters
    ----------
    poly_xy : (k, 2) array
        Convex polygon, counter-clockwise.
    lo, hi : (2,) floats
        Box corners (``lo < hi``), metres.

    Returns
    -------
    (m, 2) array
        The clipped polygon, counter-clockwise; ``m`` may be 0. Consecutive
        duplicate corners are removed.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    pts = [tuple(p) for p in np.asarray(poly_xy, np.float64)]
    # Each clip keeps s * p[axis] <= s * bound.
    for axis, bound, s in ((0, lo[0], -1.0), (0, hi[0], 1.0), (1, lo[1], -1.0), (1, hi[1], 1.0)):
        if not pts:
            break
        out: list[tuple[float, ...]] = []
        n = len(pts)
        for i in range(n):
            cur, nxt = pts[i], pts[(i + 1) % n]
            dc, dn = s * (cur[axis] - bound), s * (nxt[axis] - bound)
            if dc <= 0:
                out.append(cur)
            if (dc < 0 < dn) or (dn < 0 < dc):
                t = dc / (dc - dn)
                q = [cur[0] + t * (nxt[0] - cur[0]), cur[1] + t * (nxt[1] - cur[1])]
                q[axis] = bound  # exact on the clip line
                out.append(tuple(q))
        pts = out
    res = np.array(pts, dtype=np.float64).reshape(-1, 2)
    if len(res) > 1:
        keep = np.linalg.norm(res - np.roll(res, -1, axis=0), axis=1) > 1e-12
        res = res[keep]
    return res


class Terrain:
    """Boxes and ramps on an optional ground plane (see the module docstring).

    Parameters
    ----------
    primitives : sequence of Box or Ramp
        Solids whose footprints do not overlap (touching edges are fine).
    ground_height_m : float or None
        Height of the infinite ground plane, or None for no ground (void).
        Every top face must lie at or above it.
    name : str
        Generator name (``"stairs"``...) or ``"custom"``.
    params : mapping
        The generator parameters, kept for the JSON description.

    Raises
    ------
    TerrainError
        If footprints overlap, a top lies below the ground plane, no
        primitive and no ground is given, or an entry is not a Box or Ramp.
    """

    def __init__(
        self,
        primitives: Sequence[Primitive],
        ground_height_m: float | None = None,
        name: str = "custom",
        params: Mapping[str, Any] | None = None,
    ) -> None:
        prims = tuple(primitives)
        for i, p in enumerate(prims):
            if not isinstance(p, Box | Ramp):
                raise TerrainError(f"Terrain.primitives[{i}]: expected Box or Ramp, got {p!r}")
        if ground_height_m is not None:
            ground_height_m = _finite("Terrain", "ground_height_m", ground_height_m)
        if not prims and ground_height_m is None:
            raise TerrainError("Terrain: needs at least one primitive or a ground plane")
        if ground_height_m is not None:
            for i, p in enumerate(prims):
                low = min(p.z_start_m, p.z_end_m) if isinstance(p, Ramp) else p.z_top_m
                if low < ground_height_m:
                    raise TerrainError(
                        f"Terrain: primitive {i} has a top below the ground plane "
                        f"({low} < {ground_height_m}); a solid cannot model a pit"
                    )
        self.primitives: tuple[Primitive, ...] = prims
        self.ground_height_m: float | None = ground_height_m
        self.name = str(name)
        self.params: dict[str, Any] = dict(params or {})
        self._check_no_overlap()
        self._faces = [self._face_of(i) for i in range(len(prims))]
        fp = [p.footprint_xy() for p in prims]
        if fp:
            allp = np.vstack(fp)
            self._bounds = (allp.min(axis=0), allp.max(axis=0))
        else:
            self._bounds = (np.zeros(2), np.zeros(2))
        self._face_bounds = np.array(
            [[*f.vertices_xy.min(axis=0), *f.vertices_xy.max(axis=0)] for f in self._faces]
        ).reshape(-1, 4)

    def _check_no_overlap(self) -> None:
        from shapely.geometry import Polygon

        polys = [Polygon(p.footprint_xy()) for p in self.primitives]
        boxes = np.array([poly.bounds for poly in polys]).reshape(-1, 4)
        for i in range(len(polys)):
            cand = np.nonzero(
                (boxes[i + 1:, 0] < boxes[i, 2]) & (boxes[i + 1:, 2] > boxes[i, 0])
                & (boxes[i + 1:, 1] < boxes[i, 3]) & (boxes[i + 1:, 3] > boxes[i, 1])
            )[0] + i + 1
            for j in cand:
                a = polys[i].intersection(polys[j]).area
                if a > _OVERLAP_TOL_M2:
                    raise TerrainError(
                        f"Terrain: footprints of primitives {i} and {j} overlap by {a:.3g} m^2"
                    )

    def _face_of(self, i: int) -> Face:
        p = self.primitives[i]
        n, b = p.top_plane()
        vxy = p.footprint_xy()
        vxy.setflags(write=False)
        n.setflags(write=False)
        return Face(face_id=i, vertices_xy=vxy, normal=n, offset=float(b))

    # ------------------------------------------------------------------ queries
    @property
    def bounds_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """(min_xy, max_xy) of all footprints, metres (zeros when there are none)."""
        return self._bounds[0].copy(), self._bounds[1].copy()

    def boxes(self) -> list[Box]:
        """The :class:`Box` primitives (ramps excluded)."""
        return [p for p in self.primitives if isinstance(p, Box)]

    def ramps(self) -> list[Ramp]:
        """The :class:`Ramp` primitives."""
        return [p for p in self.primitives if isinstance(p, Ramp)]

    def height(self, xy: npt.ArrayLike) -> np.ndarray:
        """Exact terrain height at ``xy``.

        Parameters
        ----------
        xy : (..., 2) array
            World points, metres. Must be finite.

        Returns
        -------
        (...) float64 array
            Highest top surface over ``xy``; ``ground_height_m`` outside every
            footprint, or NaN there when the terrain has no ground plane.
        """
        p = _as_points(xy, 2, "Terrain.height")
        fill = np.nan if self.ground_height_m is None else self.ground_height_m
        out = np.full(p.shape[:-1], -np.inf)
        for prim in self.primitives:
            loc = prim.to_local(p)
            inside = (np.abs(loc[..., 0]) <= 0.5 * prim.size_xy[0] + _EDGE_TOL_M) & (
                np.abs(loc[..., 1]) <= 0.5 * prim.size_xy[1] + _EDGE_TOL_M
            )
            if np.any(inside):
                h = prim.top_height_local(loc)
                out = np.where(inside, np.maximum(out, h), out)
        return np.where(np.isneginf(out), fill, out)

    def faces(self) -> list[Face]:
        """Every exact steppable top face (one per primitive, id = primitive index)."""
        return list(self._faces)

    def footholds_in_window(
        self, center_xy: npt.ArrayLike, half_size_m: float, min_area_m2: float = 1e-6
    ) -> list[ConvexFoothold]:
        """Top faces clipped to the square window around ``center_xy``.

        Parameters
        ----------
        center_xy : (2,) array
            Window centre, metres.
        half_size_m : float
            Half the side of the square window (> 0), metres.
        min_area_m2 : float
            Clipped pieces with a smaller xy area are dropped.

        Returns
        -------
        list of ConvexFoothold
            One per face meeting the window, ``foothold_id`` = face id, in
            face-id order.
        """
        c = _as_points(center_xy, 2, "Terrain.footholds_in_window")
        if c.shape != (2,):
            raise TerrainError("Terrain.footholds_in_window: center_xy must have shape (2,)")
        h = float(half_size_m)
        if not (math.isfinite(h) and h > 0):
            raise TerrainError(f"Terrain.footholds_in_window: half_size_m must be > 0, got {h}")
        lo, hi = c - h, c + h
        fb = self._face_bounds
        hit = np.nonzero((fb[:, 0] <= hi[0]) & (fb[:, 2] >= lo[0])
                         & (fb[:, 1] <= hi[1]) & (fb[:, 3] >= lo[1]))[0]
        out = []
        for i in hit:
            f = self._faces[i]
            poly = clip_convex_polygon(f.vertices_xy, lo, hi)
            if len(poly) < 3 or polygon_area(poly) < min_area_m2:
                continue
            out.append(ConvexFoothold.from_polygon(poly, f.normal, f.offset,
                                                   foothold_id=f.face_id))
        return out

    def is_on_steppable_face(self, xyz: npt.ArrayLike, tol_m: float = 0.01) -> np.ndarray:
        """Whether points lie on a steppable top face.

        Parameters
        ----------
        xyz : (..., 3) array
            World points, metres.
        tol_m : float
            A point counts when its xy is inside a face (grown by ``tol_m``)
            and its z is within ``tol_m`` of that face's plane.

        Returns
        -------
        (...) bool array
        """
        p = _as_points(xyz, 3, "Terrain.is_on_steppable_face")
        tol = float(tol_m)
        if not (math.isfinite(tol) and tol >= 0):
            raise TerrainError(f"Terrain.is_on_steppable_face: tol_m must be >= 0, got {tol_m}")
        out = np.zeros(p.shape[:-1], dtype=bool)
        for prim, f in zip(self.primitives, self._faces, strict=True):
            inside = prim.inside_xy(p[..., :2], tol=tol)
            if np.any(inside):
                out |= inside & (np.abs(p[..., 2] - f.height_at(p[..., :2])) <= tol)
        return out

    # ------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (see :meth:`to_json`)."""
        return {
            "format": JSON_FORMAT,
            "version": JSON_VERSION,
            "name": self.name,
            "params": self.params,
            "ground_height_m": self.ground_height_m,
            "primitives": [p.to_dict() for p in self.primitives],
        }

    def to_json(self) -> str:
        """Small JSON description; floats round-trip exactly.

        Shape::

            {"format": "footholds.terrain", "version": 1, "name": "stairs",
             "params": {...generator parameters...}, "ground_height_m": null,
             "primitives": [{"type": "box", "center_xy": [x, y], "size_xy": [sx, sy],
                             "yaw_rad": 0.0, "z_top_m": 0.15, "z_bottom_m": -0.2},
                            {"type": "ramp", ..., "z_start_m": 0.0, "z_end_m": 0.3,
                             "z_bottom_m": -0.2}, ...]}
        """
        return json.dumps(self.to_dict(), sort_keys=True, allow_nan=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Terrain:
        """Inverse of :meth:`to_dict`; raises :class:`TerrainError` on bad input."""
        if not isinstance(data, Mapping):
            raise TerrainError("terrain description: top level must be an object")
        if data.get("format") != JSON_FORMAT or data.get("version") != JSON_VERSION:
            raise TerrainError(
                f"terrain description: expected format {JSON_FORMAT!r} version {JSON_VERSION}, "
                f"got {data.get('format')!r} version {data.get('version')!r}"
            )
        prims: list[Primitive] = []
        raw = data.get("primitives", [])
        if not isinstance(raw, list):
            raise TerrainError("terrain description: 'primitives' must be a list")
        for i, d in enumerate(raw):
            if not isinstance(d, Mapping):
                raise TerrainError(f"terrain description: primitives[{i}] must be an object")
            d = dict(d)
            kind = d.pop("type", None)
            ctor: type[Box] | type[Ramp]
            if kind == "box":
                ctor = Box
            elif kind == "ramp":
                ctor = Ramp
            else:
                raise TerrainError(f"terrain description: primitives[{i}].type {kind!r} is not "
                                   "one of ['box', 'ramp']")
            try:
                prims.append(ctor(**d))
            except TypeError as exc:
                raise TerrainError(f"terrain description: primitives[{i}]: {exc}") from exc
        params = data.get("params", {})
        if not isinstance(params, Mapping):
            raise TerrainError("terrain description: 'params' must be an object")
        return cls(prims, ground_height_m=data.get("ground_height_m"),
                   name=str(data.get("name", "custom")), params=params)

    @classmethod
    def from_json(cls, text: str | bytes) -> Terrain:
        """Parse :meth:`to_json` output."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise TerrainError(f"terrain description: invalid JSON: {exc}") from exc
        return cls.from_dict(data)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Terrain):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return (f"Terrain(name={self.name!r}, primitives={len(self.primitives)}, "
                f"ground_height_m={self.ground_height_m})")


def _as_points(value: npt.ArrayLike, dim: int, owner: str) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"{owner}: points not convertible to float: {exc}") from exc
    if p.ndim < 1 or p.shape[-1] != dim:
        raise TerrainError(f"{owner}: expected shape (..., {dim}), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise TerrainError(f"{owner}: points contain NaN or inf")
    return p


# ---------------------------------------------------------------- generators
# Every course: a run-in slab from x = -run_in_m to start_x_m at height 0, the
# feature, then a run-out slab; width width_m centred on y = 0; bottoms at
# base_depth_m below the lowest top.


def _check_course(owner: str, width_m: float, run_in_m: float, run_out_m: float,
                  start_x_m: float, base_depth_m: float) -> None:
    check_positive(owner, "width_m", width_m)
    check_positive(owner, "run_in_m", run_in_m)
    check_nonnegative(owner, "run_out_m", run_out_m)
    check_positive(owner, "base_depth_m", base_depth_m)
    if not (math.isfinite(start_x_m) and start_x_m > -run_in_m):
        raise ConfigError(f"{owner}.start_x_m must be > -run_in_m, got {start_x_m}")


@dataclass(frozen=True)
class FlatParams:
    """``"flat"``: one horizontal slab at height 0."""

    length_m: float = 20.0
    width_m: float = 10.0
    center_x_m: float = 4.0
    base_depth_m: float = 0.2
    ground_height_m: float | None = None

    def __post_init__(self) -> None:
        check_positive("FlatParams", "length_m", self.length_m)
        check_positive("FlatParams", "width_m", self.width_m)
        check_positive("FlatParams", "base_depth_m", self.base_depth_m)


@dataclass(frozen=True)
class CurbParams:
    """``"curb"``: a single step of ``rise_m`` (default 9 cm, a street curb).

    ``direction="up"``: height 0 then ``rise_m`` from ``start_x_m`` on;
    ``"down"``: 0 then ``-rise_m``; ``"up_down"``: up onto a ``top_length_m``
    long top, then back down to 0.
    """

    rise_m: float = 0.09
    direction: Direction = "up"
    start_x_m: float = 1.5
    top_length_m: float = 1.0
    width_m: float = 4.0
    run_in_m: float = 3.0
    run_out_m: float = 8.0
    base_depth_m: float = 0.2
    ground_height_m: float | None = None

    def __post_init__(self) -> None:
        o = "CurbParams"
        check_positive(o, "rise_m", self.rise_m)
        check_choice(o, "direction", self.direction, ("up", "down", "up_down"))
        check_positive(o, "top_length_m", self.top_length_m)
        _check_course(o, self.width_m, self.run_in_m, self.run_out_m, self.start_x_m,
                      self.base_depth_m)


@dataclass(frozen=True)
class StairsParams:
    """``"stairs"``: ``n_steps`` steps of ``rise_m`` by ``tread_m``.

    ``direction="up"``: climbs from 0 to ``n_steps * rise_m`` and continues
    on a run-out at the top; ``"down"``: descends from 0 to
    ``-n_steps * rise_m``; ``"up_down"``: climbs, crosses a ``landing_m``
    landing, and descends back to 0. The paper's stairs are 15 cm rises
    (e.g. treads of 1 m and 0.5 m).
    """

    rise_m: float = 0.15
    tread_m: float = 1.0
    n_steps: int = 4
    direction: Direction = "up"
    start_x_m: float = 1.5
    landing_m: float = 1.0
    width_m: float = 4.0
    run_in_m: float = 3.0
    run_out_m: float = 8.0
    base_depth_m: float = 0.2
    ground_height_m: float | None = None

    def __post_init__(self) -> None:
        o = "StairsParams"
        check_positive(o, "rise_m", self.rise_m)
        check_positive(o, "tread_m", self.tread_m)
        if not 1 <= self.n_steps <= 200:
            raise ConfigError(f"{o}.n_steps must be in [1, 200], got {self.n_steps}")
        check_choice(o, "direction", self.direction, ("up", "down", "up_down"))
        check_positive(o, "landing_m", self.landing_m)
        _check_course(o, self.width_m, self.run_in_m, self.run_out_m, self.start_x_m,
                      self.base_depth_m)


@dataclass(frozen=True)
class SteppingStonesParams:
    """``"stepping_stones"``: a grid of square-ish stones separated by gaps.

    Stones of ``stone_length_m`` x ``stone_width_m`` in ``n_rows`` rows
    (along x) and ``n_cols`` columns (along y), separated by ``gap_x_m`` /
    ``gap_y_m``, between a start platform (ending ``gap_x_m`` before the first
    row) and an end platform. Stone heights are ``height_jitter_m`` times a
    seeded uniform in [-1, 1]. The gaps are void (NaN height) unless
    ``ground_height_m`` puts a floor under them.
    """

    stone_length_m: float = 0.4
    stone_width_m: float = 0.4
    gap_x_m: float = 0.15
    gap_y_m: float = 0.1
    n_rows: int = 8
    n_cols: int = 3
    height_jitter_m: float = 0.0
    seed: int = 0
    start_x_m: float = 1.5
    run_in_m: float = 3.0
    run_out_m: float = 8.0
    base_depth_m: float = 1.0
    ground_height_m: float | None = None

    def __post_init__(self) -> None:
        o = "SteppingStonesParams"
        for name in ("stone_length_m", "stone_width_m"):
            check_positive(o, name, getattr(self, name))
        for name in ("gap_x_m", "gap_y_m", "height_jitter_m"):
            check_nonnegative(o, name, getattr(self, name))
        for name in ("n_rows", "n_cols"):
            if not 1 <= getattr(self, name) <= 200:
                raise ConfigError(f"{o}.{name} must be in [1, 200], got {getattr(self, name)}")
        if self.height_jitter_m >= self.base_depth_m:
            raise ConfigError(f"{o}.height_jitter_m must be below base_depth_m")
        width = self.n_cols * self.stone_width_m + (self.n_cols - 1) * self.gap_y_m
        _check_course(o, width, self.run_in_m, self.run_out_m, self.start_x_m,
                      self.base_depth_m)
        if self.ground_height_m is not None and self.ground_height_m > -self.height_jitter_m:
            raise ConfigError(f"{o}.ground_height_m must lie below every stone top")


@dataclass(frozen=True)
class SlopeParams:
    """``"slope"``: a ramp of ``angle_deg`` and horizontal ``length_m``.

    ``direction="up"``: 0 then rising to ``length_m * tan(angle)``;
    ``"down"``: falling to the negative of that; ``"up_down"``: up, a
    ``top_length_m`` plateau, and down back to 0.
    """

    angle_deg: float = 10.0
    length_m: float = 3.0
    direction: Direction = "up"
    start_x_m: float = 1.5
    top_length_m: float = 1.0
    width_m: float = 4.0
    run_in_m: float = 3.0
    run_out_m: float = 8.0
    base_depth_m: float = 0.2
    ground_height_m: float | None = None

    def __post_init__(self) -> None:
        o = "SlopeParams"
        if not (math.isfinite(self.angle_deg) and 0 < self.angle_deg < 60):
            raise ConfigError(f"{o}.angle_deg must be in (0, 60), got {self.angle_deg}")
        check_positive(o, "length_m", self.length_m)
        check_choice(o, "direction", self.direction, ("up", "down", "up_down"))
        check_positive(o, "top_length_m", self.top_length_m)
        _check_course(o, self.width_m, self.run_in_m, self.run_out_m, self.start_x_m,
                      self.base_depth_m)


@dataclass(frozen=True)
class RandomParams:
    """``"random"``: a seeded random course of flats, steps, ramps and gaps.

    After the run-in, segments of length in ``segment_length_m`` follow one
    another up to ``length_m``. Each is a step (height change uniform in
    ``[-max_step_m, max_step_m]``, at least 2 cm when non-zero), a ramp (up
    to ``max_slope_deg``) or flat, with the absolute height kept within
    ``max_height_m``. With probability ``split_probability`` a segment is
    split across y into two halves whose heights differ by up to
    ``max_step_m / 2``; with probability ``gap_probability`` a void gap of
    ``gap_m`` (a range) precedes it. The same seed gives the same terrain.
    """

    seed: int = 0
    length_m: float = 8.0
    width_m: float = 3.0
    segment_length_m: tuple[float, float] = (0.5, 1.2)
    max_step_m: float = 0.15
    max_slope_deg: float = 15.0
    max_height_m: float = 0.6
    split_probability: float = 0.25
    gap_probability: float = 0.1
    gap_m: tuple[float, float] = (0.1, 0.25)
    start_x_m: float = 1.5
    run_in_m: float = 3.0
    run_out_m: float = 8.0
    base_depth_m: float = 0.2
    ground_height_m: float | None = None

    def __post_init__(self) -> None:
        o = "RandomParams"
        check_positive(o, "length_m", self.length_m)
        for name in ("segment_length_m", "gap_m"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise ConfigError(f"{o}.{name} must be (lo, hi) with 0 < lo <= hi")
        check_nonnegative(o, "max_step_m", self.max_step_m)
        if not 0 <= self.max_slope_deg < 45:
            raise ConfigError(f"{o}.max_slope_deg must be in [0, 45), got {self.max_slope_deg}")
        check_nonnegative(o, "max_height_m", self.max_height_m)
        for name in ("split_probability", "gap_probability"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ConfigError(f"{o}.{name} must be in [0, 1], got {v}")
        _check_course(o, self.width_m, self.run_in_m, self.run_out_m, self.start_x_m,
                      self.base_depth_m)


class _Course:
    """Helper laying slabs and ramps along +x, full width, bottoms set at the end."""

    def __init__(self, width_m: float, x0: float) -> None:
        self.width = width_m
        self.x = x0
        self.items: list[tuple[str, float, float, float, float, float, float]] = []

    def slab(self, length: float, z: float, y0: float | None = None,
             y1: float | None = None) -> None:
        ya = -0.5 * self.width if y0 is None else y0
        yb = 0.5 * self.width if y1 is None else y1
        self.items.append(("box", self.x, self.x + length, ya, yb, z, z))

    def ramp(self, length: float, z0: float, z1: float) -> None:
        self.items.append(("ramp", self.x, self.x + length, -0.5 * self.width,
                           0.5 * self.width, z0, z1))

    def advance(self, length: float) -> None:
        self.x += length

    def build(self, base_depth_m: float) -> list[Primitive]:
        zmin = min(min(it[5], it[6]) for it in self.items)
        zb = zmin - base_depth_m
        out: list[Primitive] = []
        for kind, xa, xb, ya, yb, z0, z1 in self.items:
            c = (0.5 * (xa + xb), 0.5 * (ya + yb))
            s = (xb - xa, yb - ya)
            if kind == "box":
                out.append(Box(center_xy=c, size_xy=s, yaw_rad=0.0, z_top_m=z0, z_bottom_m=zb))
            else:
                out.append(Ramp(center_xy=c, size_xy=s, yaw_rad=0.0, z_start_m=z0, z_end_m=z1,
                                z_bottom_m=zb))
        return out


def _flat(p: FlatParams) -> list[Primitive]:
    return [Box(center_xy=(p.center_x_m, 0.0), size_xy=(p.length_m, p.width_m), yaw_rad=0.0,
                z_top_m=0.0, z_bottom_m=-p.base_depth_m)]


def _curb(p: CurbParams) -> list[Primitive]:
    c = _Course(p.width_m, -p.run_in_m)
    c.slab(p.start_x_m + p.run_in_m, 0.0)
    c.advance(p.start_x_m + p.run_in_m)
    if p.direction == "up_down":
        c.slab(p.top_length_m, p.rise_m)
        c.advance(p.top_length_m)
        c.slab(p.run_out_m, 0.0)
    else:
        c.slab(p.run_out_m, p.rise_m if p.direction == "up" else -p.rise_m)
    return c.build(p.base_depth_m)


def _stairs(p: StairsParams) -> list[Primitive]:
    c = _Course(p.width_m, -p.run_in_m)
    c.slab(p.start_x_m + p.run_in_m, 0.0)
    c.advance(p.start_x_m + p.run_in_m)
    sign = -1.0 if p.direction == "down" else 1.0
    for k in range(1, p.n_steps):
        c.slab(p.tread_m, sign * k * p.rise_m)
        c.advance(p.tread_m)
    top = sign * p.n_steps * p.rise_m
    if p.direction == "up_down":
        c.slab(p.landing_m, top)
        c.advance(p.landing_m)
        for k in range(p.n_steps - 1, 0, -1):
            c.slab(p.tread_m, k * p.rise_m)
            c.advance(p.tread_m)
        if p.run_out_m > 0:
            c.slab(p.run_out_m, 0.0)
    elif p.run_out_m > 0:
        c.slab(p.run_out_m, top)
    return c.build(p.base_depth_m)


def _stepping_stones(p: SteppingStonesParams) -> list[Primitive]:
    rng = np.random.default_rng(p.seed)
    width = p.n_cols * p.stone_width_m + (p.n_cols - 1) * p.gap_y_m
    zb = -p.height_jitter_m - p.base_depth_m
    out: list[Primitive] = []
    x_first = p.start_x_m + p.gap_x_m
    out.append(Box(center_xy=(0.5 * (p.start_x_m - p.run_in_m), 0.0),
                   size_xy=(p.start_x_m + p.run_in_m, width), yaw_rad=0.0,
                   z_top_m=0.0, z_bottom_m=zb))
    pitch_x = p.stone_length_m + p.gap_x_m
    pitch_y = p.stone_width_m + p.gap_y_m
    jitter = rng.uniform(-1.0, 1.0, size=(p.n_rows, p.n_cols)) * p.height_jitter_m
    for r in range(p.n_rows):
        for col in range(p.n_cols):
            cx = x_first + r * pitch_x + 0.5 * p.stone_length_m
            cy = -0.5 * width + col * pitch_y + 0.5 * p.stone_width_m
            out.append(Box(center_xy=(cx, cy), size_xy=(p.stone_length_m, p.stone_width_m),
                           yaw_rad=0.0, z_top_m=float(jitter[r, col]), z_bottom_m=zb))
    x_end = x_first + p.n_rows * pitch_x
    if p.run_out_m > 0:
        out.append(Box(center_xy=(x_end + 0.5 * p.run_out_m, 0.0), size_xy=(p.run_out_m, width),
                       yaw_rad=0.0, z_top_m=0.0, z_bottom_m=zb))
    return out


def _slope(p: SlopeParams) -> list[Primitive]:
    c = _Course(p.width_m, -p.run_in_m)
    c.slab(p.start_x_m + p.run_in_m, 0.0)
    c.advance(p.start_x_m + p.run_in_m)
    rise = p.length_m * math.tan(math.radians(p.angle_deg))
    top = -rise if p.direction == "down" else rise
    c.ramp(p.length_m, 0.0, top)
    c.advance(p.length_m)
    if p.direction == "up_down":
        c.slab(p.top_length_m, top)
        c.advance(p.top_length_m)
        c.ramp(p.length_m, top, 0.0)
        c.advance(p.length_m)
        if p.run_out_m > 0:
            c.slab(p.run_out_m, 0.0)
    elif p.run_out_m > 0:
        c.slab(p.run_out_m, top)
    return c.build(p.base_depth_m)


def _random(p: RandomParams) -> list[Primitive]:
    rng = np.random.default_rng(p.seed)
    c = _Course(p.width_m, -p.run_in_m)
    c.slab(p.start_x_m + p.run_in_m, 0.0)
    c.advance(p.start_x_m + p.run_in_m)
    z = 0.0
    end = p.start_x_m + p.length_m
    while c.x < end - 1e-9:
        seg = float(min(rng.uniform(*p.segment_length_m), end - c.x))
        if rng.uniform() < p.gap_probability:
            c.advance(float(rng.uniform(*p.gap_m)))
        kind = rng.choice(["flat", "step", "ramp"], p=[0.3, 0.45, 0.25])
        if kind == "ramp" and p.max_slope_deg > 0:
            dz = seg * math.tan(math.radians(rng.uniform(-p.max_slope_deg, p.max_slope_deg)))
            dz = float(np.clip(z + dz, -p.max_height_m, p.max_height_m) - z)
            if abs(dz) > 1e-3:
                c.ramp(seg, z, z + dz)
                c.advance(seg)
                z += dz
                continue
        if kind == "step" and p.max_step_m > 0:
            dz = float(rng.uniform(-p.max_step_m, p.max_step_m))
            if abs(dz) < 0.02:
                dz = math.copysign(min(0.02, p.max_step_m), dz)
            z = float(np.clip(z + dz, -p.max_height_m, p.max_height_m))
        if rng.uniform() < p.split_probability:
            dz_side = float(rng.uniform(-0.5, 0.5) * p.max_step_m)
            left_right = [z, float(np.clip(z + dz_side, -p.max_height_m, p.max_height_m))]
            if rng.uniform() < 0.5:
                left_right.reverse()
            c.slab(seg, left_right[0], 0.0, 0.5 * p.width_m)
            c.slab(seg, left_right[1], -0.5 * p.width_m, 0.0)
        else:
            c.slab(seg, z)
        c.advance(seg)
    if p.run_out_m > 0:
        c.slab(p.run_out_m, z)
    return c.build(p.base_depth_m)


_GENERATORS: dict[str, tuple[type, Callable[[Any], list[Primitive]]]] = {
    "flat": (FlatParams, _flat),
    "curb": (CurbParams, _curb),
    "stairs": (StairsParams, _stairs),
    "stepping_stones": (SteppingStonesParams, _stepping_stones),
    "slope": (SlopeParams, _slope),
    "random": (RandomParams, _random),
}

#: Names accepted by :func:`make_terrain`.
TERRAIN_NAMES: tuple[str, ...] = tuple(_GENERATORS)


def make_terrain(name: str, **params: Any) -> Terrain:
    """Build a built-in terrain.

    Parameters
    ----------
    name : {"flat", "curb", "stairs", "stepping_stones", "slope", "random"}
        Generator name.
    **params
        Fields of the generator's parameter dataclass (:class:`StairsParams`
        for ``"stairs"``...), for example ``rise_m``, ``tread_m``,
        ``direction`` ("up", "down", "up_down"), ``seed``.

    Returns
    -------
    Terrain
        With ``name`` and the full effective parameters recorded.

    Raises
    ------
    ConfigError
        On an unknown name or parameter (the message lists the valid ones) or
        an out-of-range value.

    Examples
    --------
    >>> t = make_terrain("curb")
    >>> float(t.height([2.0, 0.0])), float(t.height([1.0, 0.0]))
    (0.09, 0.0)
    >>> make_terrain("hills")
    Traceback (most recent call last):
    ...
    foothold_api.errors.ConfigError: unknown terrain 'hills'; valid names: flat, curb, \
stairs, stepping_stones, slope, random
    """
    if name not in _GENERATORS:
        raise ConfigError(f"unknown terrain {name!r}; valid names: {', '.join(TERRAIN_NAMES)}")
    cls, gen = _GENERATORS[name]
    cfg: Any = from_mapping(cls, params)
    prims = gen(cfg)

    log.debug("make_terrain %s: %d primitives", name, len(prims))
    return Terrain(prims, ground_height_m=cfg.ground_height_m, name=name, params=to_dict(cfg))
