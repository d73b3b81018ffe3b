"""ALIP model-predictive footstep controller (MPFC) as an exact MIQP.

The controller of Acosta & Posa 2023, section "MIQP Model Predictive Footstep
Controller" (eq. ``mpfc``), solved exactly by the project's own
branch-and-bound (``controller_client.mpfc_bnb``) with DAQP for the QPs.

Usage
-----
Set the controller up once, then call :meth:`MPFC.solve` at 50-200 Hz::

    mpfc = MPFC(MPFCParams())
    sol = mpfc.solve(x0, stance_foot, "left", footholds, v_des, t_remaining_s,
                     yaw_rad=yaw)
    if sol:                                  # falsy when infeasible
        target = sol.next_footstep_world     # (3,) swing-foot target, odom
        u_ankle = sol.ankle_torque_now_nm    # sagittal ankle torque, N m
        com_plan = sol.states[0]             # (K, 4) ALIP plan of this stance

Inputs (all in SI units)
------------------------
``x0``
    ALIP state ``[x_com, y_com, L_x, L_y]`` now, in the stance frame: the
    CoM position relative to the stance contact point and the angular
    momentum about it, both along the yaw-frame axes.
``stance_foot``
    (3,) stance contact point in ``odom`` (the frame of the footholds).
``stance_side``
    ``"left"`` or ``"right"``.
``footholds``
    ``foothold_api.ConvexFoothold`` list in ``odom``.
``v_des``
    (2,) desired walking velocity in the yaw frame (m/s).
``t_remaining_s``
    Time left in the current single stance, in ``[0, t_ss_s]``.
``yaw_rad`` (keyword)
    Yaw of the yaw frame ``Y`` in ``odom``; the stance frame ``S`` has the
    axes of ``Y`` and its origin at ``stance_foot``.

Formulation (after the paper, with the authors' code where the paper is silent)
------------------------------------------------------------------------------
* ``N`` stance modes of ``K`` knots (defaults 3 and 10). Mode 1 is the
  current stance: its knots are spread over ``t_remaining_s``; modes 2..N
  last ``t_ss_s``. ``x_{n,k+1} = A_d x_{n,k} + B_d u_{n,k}`` (exact
  discretisation) and ``x_{n+1,1} = A_r x_{n,K} + B_r (p_{n+1} - p_n)``.
* Cost: ``sum_{n,k<K} x~' Q x~ + R u^2 + x~_{N,K}' Q_f x~_{N,K}`` with ``x~``
  the error from the period-2 reference orbit (section "Reference Design"),
  timed so that mode 1's reference is the orbit ``t_ss_s - t_remaining_s``
  into its stance. ``Q_f`` solves the discrete Riccati equation of the
  step-to-step system ``(A_s, B_s)`` with state weight ``Q`` and step weight
  ``terminal_step_weight`` (the authors' choice of a Riccati terminal cost,
  ANCHOR_FACTS; the step weight is not published and is a parameter here).
* Footsteps ``p_2 .. p_N`` are 3D in the stance frame. Per step, one binary
  per foothold, exactly one chosen, big-M (``big_m``, paper: 10) on the
  normalised half-spaces and on both sides of the plane equality (eq.
  ``bigM``). The height of a step enters only its plane equality, so the
  solver eliminates it (``mpfc_bnb``).
* CoM box ``|x_com| <= com_x_limit_m``, ``|y_com| <= com_y_limit_m`` at every
  knot but the fixed first one, softened by one slack with weight
  ``com_box_slack_weight`` as in the authors' code (0 makes it hard);
  ``|u| <= ankle_torque_limit_nm`` (paper: 5 N m); no foot crossing: the
  swing foot lands at least ``no_crossing_margin_m`` to its own side of the
  stance foot's x-z plane (authors: 5 cm). Optionally (not in the paper)
  ``|x(p_{j+1} - p_j)| <= max_step_length_m`` on every step, the current
  stance foot included, as general rows (the branch-and-bound's every QP
  holds them).
* End of swing: when ``t_remaining_s <= end_of_swing_time_s`` (0.25 s) and
  the previous solve was in this same stance, the next footstep's xy is
  boxed to ``+- end_of_swing_box_m`` (0.10 m) around that solve's next
  footstep.

Foothold pruning (the rule)
---------------------------
A foothold is kept when the xy distance from its polygon to the *anchor
point* is at most ``reach_radius_m`` (1.8 m, the authors' value); the anchor
is the previous solve's next footstep when that solve was in this same
stance, otherwise the reference next footstep. At most ``max_footholds`` are
kept (the closest; ties by input order). The authors keep up to 20; the
default here is 15 so the Gurobi verification backend fits its size-limited
pip licence (~200 variables with quadratic terms).

Warm start
----------
The previous solve's foothold assignment (by ``foothold_id``; shifted by one
step when the stance has switched) is the first incumbent of the
branch-and-bound (tried once the search has processed one node without
finding one). :meth:`MPFC.reset` forgets it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import scipy.linalg

from controller_client.alip import AlipModel, ReferenceOrbit, ResetHold, stance_sign
from controller_client.mpfc_bnb import INF, CondensedMIQP, corners_from_halfspaces, solve_bnb
from foothold_api.config import check_choice, check_nonnegative, check_positive, check_range
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold

__all__ = [
    "MPFC",
    "MPFCParams",
    "MPFCProblem",
    "MPFCSolution",
    "MPFCStatus",
    "StanceFoothold",
    "condense",
    "select_footholds",
    "stack_footholds",
    "StackedFootholds",
    "rot_z",
]

log = logging.getLogger(__name__)

_EYE4 = np.eye(4)
_EYE4.setflags(write=False)


@dataclass(frozen=True)
class MPFCParams:
    """MPFC parameters (defaults: the paper, else the authors' simulation gains).

    Parameters
    ----------
    mass_kg, com_height_m, gravity_mps2 : float
        ALIP model (Cassie ~33 kg; H = 0.85 m in the authors' simulation).
    n_modes : int
        Stance modes ``N`` in the horizon (authors' simulation: 3).
    n_knots : int
        Knots ``K`` per mode (the issue's problem family: 10).
    t_ss_s, t_ds_s : float
        Single / double stance durations (authors' simulation: 0.32 / 0.10 s).
    stance_width_m : float
        Reference stance width ``l`` (authors' simulation: 0.30 m).
    reset_hold : {"foh", "zoh"}
        Double-stance CoP profile of the reset map (paper: first-order hold).
    q_diag : 4 floats
        Diagonal of ``Q`` (authors' simulation: 1, 2, 0.02, 0.02).
    r_weight : float
        Ankle-torque weight ``R`` in 1/(N m)^2 (authors' simulation: 100).
    terminal_step_weight : float
        Step weight of the Riccati problem giving ``Q_f`` (1/m^2).
    big_m : float
        Big-M of eq. ``bigM`` in metres (paper: 10).
    ankle_torque_limit_nm : float
        ``|u|`` bound (paper: 5 N m).
    com_x_limit_m, com_y_limit_m : float
        CoM box half-widths relative to the stance foot (authors: 0.45, 0.35).
    com_box_slack_weight : float
        Quadratic weight of the single CoM-box slack (0: hard box).
    no_crossing_margin_m : float
        Lateral clearance of the swing foot (authors: 0.05 m).
    end_of_swing_time_s, end_of_swing_box_m : float
        End-of-swing box (0.25 s, 0.10 m; ANCHOR_FACTS).
    reach_radius_m : float
        Pruning radius (1.8 m, authors).
    max_footholds : int
        Footholds kept after pruning (see module docstring).
    bnb_rel_tol : float
        Relative optimality tolerance of the branch-and-bound.
    qp_primal_tol_m : float
        DAQP primal feasibility tolerance.
    max_qps : int
        QP budget per solve (0: none).
    time_budget_s : float
        Wall-time budget per solve, read from the injected clock (0: none).
    max_step_length_m : float or None
        Bound on the sagittal (yaw-frame x) length of every step,
        ``|x(p_{j+1} - p_j)| <= max_step_length_m`` with ``p_1`` the stance
        foot (two general rows per step). None (default): no such rows. Not
        in the paper; the walker's swing reach (docs/walking.md).
    """

    mass_kg: float = 33.0
    com_height_m: float = 0.85
    gravity_mps2: float = 9.81
    n_modes: int = 3
    n_knots: int = 10
    t_ss_s: float = 0.32
    t_ds_s: float = 0.10
    stance_width_m: float = 0.30
    reset_hold: str = "foh"
    q_diag: tuple[float, float, float, float] = (1.0, 2.0, 0.02, 0.02)
    r_weight: float = 100.0
    terminal_step_weight: float = 100.0
    big_m: float = 10.0
    ankle_torque_limit_nm: float = 5.0
    com_x_limit_m: float = 0.45
    com_y_limit_m: float = 0.35
    com_box_slack_weight: float = 1.0e4
    no_crossing_margin_m: float = 0.05
    end_of_swing_time_s: float = 0.25
    end_of_swing_box_m: float = 0.10
    reach_radius_m: float = 1.8
    max_footholds: int = 15
    bnb_rel_tol: float = 1e-9
    qp_primal_tol_m: float = 1e-9
    max_qps: int = 0
    time_budget_s: float = 0.0
    max_step_length_m: float | None = None

    def __post_init__(self) -> None:
        o = "MPFCParams"
        for name in ("mass_kg", "com_height_m", "gravity_mps2", "t_ss_s", "t_ds_s",
                     "r_weight", "terminal_step_weight", "big_m", "ankle_torque_limit_nm",
                     "com_x_limit_m", "com_y_limit_m", "reach_radius_m", "bnb_rel_tol",
                     "qp_primal_tol_m"):
            check_positive(o, name, getattr(self, name))
        for name in ("stance_width_m", "com_box_slack_weight", "no_crossing_margin_m",
                     "end_of_swing_time_s", "end_of_swing_box_m", "time_budget_s"):
            check_nonnegative(o, name, getattr(self, name))
        for name in ("n_modes", "n_knots", "max_footholds", "max_qps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{o}.{name} must be an int, got {v!r}")
        check_range(o, "n_modes", self.n_modes, 1, 10)
        check_range(o, "n_knots", self.n_knots, 2, 100)
        check_range(o, "max_footholds", self.max_footholds, 1, 64)
        check_nonnegative(o, "max_qps", self.max_qps)
        check_choice(o, "reset_hold", self.reset_hold, ("foh", "zoh"))
        if len(self.q_diag) != 4 or any(not (math.isfinite(q) and q > 0) for q in self.q_diag):
            raise ConfigError(f"{o}.q_diag must be 4 positive numbers, got {self.q_diag!r}")
        if self.max_step_length_m is not None:
            v = self.max_step_length_m
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{o}.max_step_length_m must be a number or None, got {v!r}")
            check_positive(o, "max_step_length_m", float(v))

    @property
    def alip(self) -> AlipModel:
        """The ALIP model of these parameters."""
        return AlipModel(self.mass_kg, self.com_height_m, self.gravity_mps2)


class MPFCStatus(enum.Enum):
    """Outcome of one MPFC solve."""

    OPTIMAL = "optimal"
    #: The time or QP budget ran out; the result is the best incumbent found.
    BUDGET = "budget"
    INFEASIBLE = "infeasible"


@dataclass(frozen=True)
class StanceFoothold:
    """A foothold expressed in the stance frame.

    Attributes
    ----------
    F : (m, 2) array
        Unit half-space rows, ``F p_xy <= c``.
    c : (m,) array
    normal : (3,) array
        Unit plane normal, ``normal . p = offset``.
    offset : float
    vertices : (k, 3) array
    foothold_id : int
    source_index : int
        Index in the list given to :meth:`MPFC.solve`.
    """

    F: np.ndarray
    c: np.ndarray
    normal: np.ndarray
    offset: float
    vertices: np.ndarray
    foothold_id: int
    source_index: int

    def height_at(self, xy: npt.ArrayLike) -> float:
        """Plane height at stance-frame ``xy`` (2,)."""
        p = np.asarray(xy, float)
        return float((self.offset - self.normal[:2] @ p) / self.normal[2])


@dataclass(frozen=True)
class FootholdArrays:
    """Footholds in the stance frame, stacked for vectorised use.

    Attributes
    ----------
    Fs : (sum m_i, 2) array
        Unit half-space rows of every foothold; ``Fs p_xy <= cs`` inside.
    cs : (sum m_i,) array
    row_start : (nf + 1,) int array
        Rows of foothold ``i`` are ``row_start[i]:row_start[i + 1]``.
    normal : (nf, 3) array
        Plane unit normals (``normal . p = offset``).
    offset : (nf,) array
    vertices : (sum k_i, 3) array
    vert_start : (nf + 1,) int array
    foothold_id : (nf,) int array
    source_index : (nf,) int array
        Index of each foothold in the list given to :meth:`MPFC.solve`.
    corners : (sum m_i, 2) array, optional
        Corners recomputed from the half-spaces
        (:func:`~controller_client.mpfc_bnb.corners_from_halfspaces`).
    corners_ok : (nf,) bool array, optional
    corner_source : callable, optional
        Returns ``(corners, corners_ok)`` on demand when they are not given
        (only a branch-and-bound that branches needs them).
    """

    Fs: np.ndarray
    cs: np.ndarray
    row_start: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    vertices: np.ndarray
    vert_start: np.ndarray
    foothold_id: np.ndarray
    source_index: np.ndarray
    corners: np.ndarray | None = None
    corners_ok: np.ndarray | None = None
    corner_source: Callable[[], tuple[np.ndarray, np.ndarray]] | None = field(
        default=None, repr=False, compare=False)

    @property
    def n(self) -> int:
        """Number of footholds."""
        return int(self.row_start.shape[0] - 1)

    def height_at(self, i: int, xy: np.ndarray) -> float:
        """Height of foothold ``i``'s plane at stance-frame ``xy`` (2,)."""
        n = self.normal[i]
        return float((self.offset[i] - n[:2] @ xy) / n[2])

    def items(self) -> list[StanceFoothold]:
        """One :class:`StanceFoothold` per foothold (views into the arrays)."""
        rs, vs = self.row_start.tolist(), self.vert_start.tolist()
        return [
            StanceFoothold(F=self.Fs[rs[i]:rs[i + 1]], c=self.cs[rs[i]:rs[i + 1]],
                           normal=self.normal[i], offset=float(self.offset[i]),
                           vertices=self.vertices[vs[i]:vs[i + 1]],
                           foothold_id=int(self.foothold_id[i]),
                           source_index=int(self.source_index[i]))
            for i in range(self.n)
        ]

    @staticmethod
    def empty() -> FootholdArrays:
        """No footholds."""
        z = np.zeros(0)
        zi = np.zeros(1, dtype=np.intp)
        return FootholdArrays(np.zeros((0, 2)), z, zi, np.zeros((0, 3)), z, np.zeros((0, 3)),
                              zi, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.intp))


def rot_z(yaw_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about z by ``yaw_rad``."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class StackedFootholds:
    """``odom`` footholds stacked once (rows, vertices) for fast selection.

    The per-edge data (:meth:`edges`) and the polygon corners recomputed from
    the half-spaces (:meth:`corner_data`) are computed on first use and kept
    with the stack.
    """

    A: np.ndarray
    c: np.ndarray
    V: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    rows: np.ndarray
    verts: np.ndarray
    ids: np.ndarray
    source: np.ndarray
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @property
    def nrows(self) -> np.ndarray:
        """Half-space rows per foothold (n,)."""
        return np.diff(self.rows)

    @property
    def nverts(self) -> np.ndarray:
        """Vertices per foothold (n,)."""
        return np.diff(self.verts)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """``(nxt, inv_len2)``: next vertex of each vertex (cyclic per polygon) and the
        inverse squared xy length of the edge to it (0 for a degenerate edge) (cached)."""
        if "nxt" not in self._cache:
            verts = self.verts
            nxt = np.arange(1, self.V.shape[0] + 1)
            nxt[verts[1:] - 1] = verts[:-1]
            edge = self.V[nxt, :2] - self.V[:, :2]
            len2 = np.einsum("ij,ij->i", edge, edge)
            self._cache["nxt"] = nxt
            self._cache["inv_len2"] = np.divide(1.0, len2, out=np.zeros_like(len2),
                                                where=len2 > 0)
        return self._cache["nxt"], self._cache["inv_len2"]

    def corner_data(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~controller_client.mpfc_bnb.corners_from_halfspaces` of the stack (cached)."""
        if "corners" not in self._cache:
            V, ok = corners_from_halfspaces(self.A, self.c, self.rows)
            self._cache["corners"], self._cache["ok"] = V, ok
        return self._cache["corners"], self._cache["ok"]


def _stance_corners(W: StackedFootholds, stance_foot: np.ndarray, R: np.ndarray,
                    within: np.ndarray | None, row_mask: np.ndarray | None,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Corners of the kept footholds in the stance frame (for ``FootholdArrays.corner_source``)."""
    V, ok = W.corner_data()
    V_s = (V - stance_foot[:2]) @ R[:2, :2]
    if within is None or row_mask is None:
        return V_s, ok
    return V_s[row_mask], ok[within]


def stack_footholds(footholds: Sequence[ConvexFoothold]) -> StackedFootholds:
    """Stack ``footholds`` (non-empty) for :func:`select_footholds`."""
    # One pass over the footholds (this runs on every solve with new foothold objects).
    As, cs, Vl, normals, offsets, ids = [], [], [], [], [], []
    rows, verts = [0], [0]
    for f in footholds:
        A, V = f.A, f.vertices
        As.append(A)
        cs.append(f.c)
        Vl.append(V)
        normals.append(f.normal)
        offsets.append(f.offset)
        ids.append(f.foothold_id)
        rows.append(rows[-1] + A.shape[0])
        verts.append(verts[-1] + V.shape[0])
    n = len(As)
    return StackedFootholds(A=np.concatenate(As), c=np.concatenate(cs), V=np.concatenate(Vl),
                            normals=np.concatenate(normals).reshape(n, 3),
                            offsets=np.array(offsets, dtype=float),
                            rows=np.array(rows, dtype=np.intp),
                            verts=np.array(verts, dtype=np.intp),
                            ids=np.array(ids, dtype=np.int64), source=_arange(n))


@functools.lru_cache(maxsize=8)
def _arange(n: int) -> np.ndarray:
    """``np.arange(n)`` as intp, read-only (cached: the identity source index of a stack)."""
    a = np.arange(n, dtype=np.intp)
    a.setflags(write=False)
    return a


def select_footholds(
    footholds: Sequence[ConvexFoothold],
    stance_foot: np.ndarray,
    R: np.ndarray,
    anchor_xy: np.ndarray,
    radius_m: float,
    max_count: int,
    stacked: StackedFootholds | None = None,
) -> tuple[FootholdArrays, np.ndarray]:
    """Express ``odom`` footholds in the stance frame and prune them (the documented rule).

    The stance frame is ``p_S = R' (p_W - stance_foot)``. A foothold is kept
    when the xy distance from its polygon to ``anchor_xy`` (stance frame) is
    at most ``radius_m``; when more than ``max_count`` qualify, the closest
    are kept (ties in input order). Kept footholds stay in input order.

    Parameters
    ----------
    footholds : sequence of ConvexFoothold
    stance_foot : (3,) array
        Origin of the stance frame in ``odom`` (m).
    R : (3, 3) array
        Rotation of the yaw frame in ``odom`` (about z).
    anchor_xy : (2,) array
        Pruning anchor in the stance frame (m).
    radius_m : float
    max_count : int
    stacked : StackedFootholds, optional
        ``stack_footholds(footholds)``, when the caller keeps it.

    Returns
    -------
    kept : FootholdArrays
    distances_m : (len(footholds),) array
        Distance of every given foothold to the anchor.
    """
    kept, dist = _select(footholds, stance_foot, R, anchor_xy, radius_m, max_count, stacked,
                         need_distances=True)
    assert dist is not None
    return kept, dist


def _select(
    footholds: Sequence[ConvexFoothold],
    stance_foot: np.ndarray,
    R: np.ndarray,
    anchor_xy: np.ndarray,
    radius_m: float,
    max_count: int,
    stacked: StackedFootholds | None,
    need_distances: bool,
) -> tuple[FootholdArrays, np.ndarray | None]:
    """:func:`select_footholds`; without ``need_distances`` the distances may be skipped.

    They are skipped when no more than ``max_count`` footholds are given and
    every vertex lies within ``radius_m`` of the anchor: every polygon is then
    within reach and all are kept, as the rule says.
    """
    if not footholds:
        return FootholdArrays.empty(), np.zeros(0)
    W = stacked if stacked is not None else stack_footholds(footholds)
    n = len(footholds)
    R2 = R[:2, :2]
    F_s = W.A @ R2
    c_s = W.c - W.A @ stance_foot[:2]
    V_s = (W.V - stance_foot) @ R
    n_s = W.normals @ R
    offsets = W.offsets - W.normals @ stance_foot
    rows, verts = W.rows, W.verts
    dist: np.ndarray | None = None
    a = V_s[:, :2]
    measure = need_distances or n > max_count
    if not measure:
        d2 = a - anchor_xy
        d2 *= d2
        measure = float(np.maximum.reduce(np.add.reduce(d2, axis=1))) > radius_m * radius_m
    if measure:
        # Distance from the anchor to each polygon: 0 inside, else to the nearest edge.
        inside = np.maximum.reduceat(F_s @ anchor_xy - c_s, rows[:-1]) <= 0.0
        nxt, inv_len2 = W.edges()
        ab = a[nxt] - a
        t = np.clip(np.einsum("ij,ij->i", anchor_xy - a, ab) * inv_len2, 0.0, 1.0)
        d = np.sqrt(np.sum((a + t[:, None] * ab - anchor_xy) ** 2, axis=1))
        dist = np.minimum.reduceat(d, verts[:-1])
        dist[inside] = 0.0
        within = np.flatnonzero(dist <= radius_m)
        if within.shape[0] > max_count:
            within = np.sort(within[np.argsort(dist[within], kind="stable")[:max_count]])
        n_within = within.shape[0]
    else:
        n_within = n
    if n_within == n:
        kept = FootholdArrays(Fs=F_s, cs=c_s, row_start=rows, normal=n_s, offset=offsets,
                              vertices=V_s, vert_start=verts, foothold_id=W.ids,
                              source_index=W.source,
                              corner_source=functools.partial(_stance_corners, W, stance_foot,
                                                              R, None, None))
        return kept, dist
    mask = np.zeros(n, dtype=bool)
    mask[within] = True
    nrows, nverts = W.nrows, W.nverts
    row_mask = np.repeat(mask, nrows)
    vert_mask = np.repeat(mask, nverts)
    kept = FootholdArrays(
        Fs=F_s[row_mask], cs=c_s[row_mask],
        row_start=np.concatenate([[0], np.cumsum(nrows[within])]).astype(np.intp),
        normal=n_s[within], offset=offsets[within], vertices=V_s[vert_mask],
        vert_start=np.concatenate([[0], np.cumsum(nverts[within])]).astype(np.intp),
        foothold_id=W.ids[within], source_index=within.astype(np.intp),
        corner_source=functools.partial(_stance_corners, W, stance_foot, R, within, row_mask),
    )
    return kept, dist


@dataclass
class MPFCProblem:
    """One MPFC instance in the stance frame, after pruning (backend-independent).

    Every backend (the project's branch-and-bound, Gurobi, SCIP, brute force)
    solves exactly this data.

    Attributes
    ----------
    params : MPFCParams
    x0 : (4,) array
        Initial ALIP state.
    sides : tuple of str
        Stance side of each mode.
    dt : (N,) array
        Knot spacing of each mode (s).
    Ad : (N, 4, 4) array
    Bd : (N, 4) array
    A_r : (4, 4) array
    B_r : (4, 2) array
        xy columns of the reset map's step input.
    x_ref : (N, K, 4) array
        Reference ALIP states.
    p_ref : (N - 1, 3) array
        Reference footsteps (stance frame; heights 0).
    Q, Qf : (4, 4) arrays
    fh : FootholdArrays
        Footholds after pruning (``footholds`` gives them one by one).
    eos_center : (2,) array or None
        End-of-swing box centre for the next footstep (None: inactive).
    sqrt_w : (N, K, 4, 4) array, optional
        ``L`` with ``L' L`` the state weight of each knot (precomputed by
        :class:`MPFC`; derived from ``Q``/``Qf`` when absent).
    phi0 : (K, 4, 4) array, optional
        ``Ad[0]^k`` for ``k < K`` (closed form, from :class:`MPFC`).
    x_ref_tail_w : ((N-1) K 4,) array, optional
        ``Lw x_ref`` of modes 2..N (``Lw`` of :meth:`sqrt_weights`), from
        :class:`MPFC`'s reference map; derived when absent.
    disturbance_nm : (2,) array or None
        Known constant moments ``(d_sagittal, d_lateral)`` (N m) added to
        ``dL_y/dt`` and ``dL_x/dt`` over the whole horizon (single and double
        stance); None: none (the paper's model).
    Ed : (N, 4) array or None
        Per-mode discrete effect of the disturbance over one knot interval,
        ``A^-1 (A_d - I) E d`` (the ankle torque's discretisation).
    r_d : (4,) array or None
        The disturbance's effect over double stance, ``A^-1 (A_r - I) E d``,
        added to the reset map.
    """

    params: MPFCParams
    x0: np.ndarray
    sides: tuple[str, ...]
    dt: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    A_r: np.ndarray
    B_r: np.ndarray
    x_ref: np.ndarray
    p_ref: np.ndarray
    Q: np.ndarray
    Qf: np.ndarray
    fh: FootholdArrays
    eos_center: np.ndarray | None = None
    sqrt_w: np.ndarray | None = field(default=None, repr=False)
    phi0: np.ndarray | None = field(default=None, repr=False)
    x_ref_tail_w: np.ndarray | None = field(default=None, repr=False)
    disturbance_nm: np.ndarray | None = None
    Ed: np.ndarray | None = field(default=None, repr=False)
    r_d: np.ndarray | None = field(default=None, repr=False)

    @functools.cached_property
    def disturbance_response(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The states' response to the disturbance alone, or None without one.

        Returns ``(Xd0, Dtail)``: ``Xd0`` (K, 4) mode 1's knots from a zero
        initial state, ``Dtail`` (N-1, K, 4) modes 2..N's knots when mode 1 ends
        at zero; with inputs and footsteps at zero. The whole response is
        ``Xd0`` for mode 1 and ``T Xd0[K-1] + Dtail`` for the tail (``T`` of
        :class:`TailStructure`).
        """
        if self.Ed is None or self.r_d is None:
            return None
        N, K = self.N, self.K
        Xd0 = np.zeros((K, 4))
        for k in range(K - 1):
            Xd0[k + 1] = self.Ad[0] @ Xd0[k] + self.Ed[0]
        Dtail = np.zeros((N - 1, K, 4))
        c = self.r_d
        for n in range(1, N):
            Dtail[n - 1, 0] = c
            for k in range(K - 1):
                Dtail[n - 1, k + 1] = self.Ad[n] @ Dtail[n - 1, k] + self.Ed[n]
            c = self.A_r @ Dtail[n - 1, K - 1] + self.r_d
        return Xd0, Dtail

    @functools.cached_property
    def footholds(self) -> list[StanceFoothold]:
        """The pruned footholds as objects (index = the solver's foothold index)."""
        return self.fh.items()

    @property
    def N(self) -> int:  # noqa: N802 - the paper's symbol
        return int(self.params.n_modes)

    @property
    def K(self) -> int:  # noqa: N802 - the paper's symbol
        return int(self.params.n_knots)

    @property
    def n_steps(self) -> int:
        """Future footsteps ``N - 1``."""
        return self.N - 1

    @property
    def has_slack(self) -> bool:
        return self.params.com_box_slack_weight > 0

    def sqrt_weights(self) -> np.ndarray:
        """``L`` (N, K, 4, 4) with ``L' L`` the state weight of each knot."""
        if self.sqrt_w is not None:
            return self.sqrt_w
        L = np.zeros((self.N, self.K, 4, 4))
        L[:, : self.K - 1] = np.linalg.cholesky(self.Q).T
        L[self.N - 1, self.K - 1] = np.linalg.cholesky(self.Qf).T
        return L

    def knot_weight(self, n: int, k: int) -> np.ndarray:
        """State weight (4, 4) of knot ``(n, k)`` in the cost (0-based)."""
        if n == self.N - 1 and k == self.K - 1:
            return self.Qf
        if k == self.K - 1:
            return np.zeros((4, 4))
        return self.Q


@dataclass(frozen=True)
class Condensed:
    """Condensed QP data plus the affine map back to states.

    ``X = X0 + Gx @ z`` with ``X`` of shape (N, K, 4) flattened; ``z`` holds
    ``[u (N (K-1)), p_xy (2 (N-1)), slack (0 or 1)]``. The fast path of
    :func:`condense` does not form ``Gx``; :meth:`states` evaluates the map
    directly and ``X0`` / ``Gx`` are computed on first access.
    """

    miqp: CondensedMIQP
    n_u: int
    p_cols: np.ndarray
    slack_col: int | None
    _X0: np.ndarray | None = field(default=None, repr=False)
    _Gx: np.ndarray | None = field(default=None, repr=False)
    _parts: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, repr=False)
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    #: The tail's disturbance response when mode 1 ends at zero ((N-1) K 4,), or None.
    _dtail: np.ndarray | None = field(default=None, repr=False)

    def _expand(self) -> None:
        # Mode 1: X1 = X1free + Gam0 u1; tail: T x_{1,K} + C z (see TailStructure).
        assert self._parts is not None
        X1free, Gam0, T, C, Xt_free = self._parts
        N = C.shape[0] + 1
        K = Gam0.shape[0]
        nz = C.shape[-1]
        X0 = np.empty((N, K, 4))
        X0[0] = X1free
        X0[1:] = Xt_free.reshape(N - 1, K, 4)
        Gx = np.empty((N, K, 4, nz))
        Gx[0] = 0.0
        Gx[0, :, :, : K - 1] = Gam0
        Gx[1:] = C
        Gx[1:, :, :, : K - 1] += T @ Gam0[K - 1]
        self._cache["X0"], self._cache["Gx"] = X0, Gx

    @property
    def X0(self) -> np.ndarray:  # noqa: N802 - the module's symbol
        """(N, K, 4) free response."""
        if self._X0 is not None:
            return self._X0
        if "X0" not in self._cache:
            self._expand()
        return self._cache["X0"]

    @property
    def Gx(self) -> np.ndarray:  # noqa: N802 - the module's symbol
        """(N, K, 4, nz) forced response."""
        if self._Gx is not None:
            return self._Gx
        if "Gx" not in self._cache:
            self._expand()
        return self._cache["Gx"]

    def states(self, z: np.ndarray) -> np.ndarray:
        """ALIP states (N, K, 4) of the plan ``z`` (nz,)."""
        if self._parts is None or self._X0 is not None:
            nz = self.Gx.shape[-1]
            return (self.X0.reshape(-1) + self.Gx.reshape(-1, nz) @ z).reshape(self.X0.shape)
        X1free, Gam0, T, C, Xt_free = self._parts
        N, K = C.shape[0] + 1, Gam0.shape[0]
        out = np.empty((N, K, 4))
        out[0] = X1free
        out[0] += Gam0 @ z[: K - 1]
        xt = T.reshape(-1, 4) @ out[0, K - 1]
        xt += C.reshape(xt.shape[0], -1) @ z
        if self._dtail is not None:
            xt += self._dtail
        out[1:] = xt.reshape(N - 1, K, 4)
        return out


def _propagators(Ad: np.ndarray, Bd: np.ndarray, K: int, cache: bool = True,
                 Phi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Free response ``Phi[k] = Ad^k`` (K, 4, 4) and forced response ``Gam`` (K, 4, K-1).

    ``x_k = Phi[k] x_0 + Gam[k] u`` with ``Gam[k][:, l] = Ad^(k-1-l) Bd`` for ``l < k``.
    ``Phi`` may be given (e.g. from the closed-form matrix exponential).
    """
    key = (Ad.tobytes(), Bd.tobytes(), K)
    hit = _PROPAGATOR_CACHE.get(key) if cache else None
    if hit is not None:
        return hit
    if Phi is None:
        Phi = np.empty((K, 4, 4))
        Phi[0] = np.eye(4)
        for k in range(1, K):
            Phi[k] = Ad @ Phi[k - 1]
    PB = Phi[:-1] @ Bd  # (K-1, 4): Ad^i Bd
    Gam = np.zeros((K, 4, K - 1))
    k_idx, l_idx, d_idx = _tril(K - 1)
    Gam[k_idx + 1, :, l_idx] = PB[d_idx]
    if not cache:
        return Phi, Gam
    Phi.setflags(write=False)
    Gam.setflags(write=False)
    if len(_PROPAGATOR_CACHE) >= 16:
        _PROPAGATOR_CACHE.pop(next(iter(_PROPAGATOR_CACHE)))
    _PROPAGATOR_CACHE[key] = (Phi, Gam)
    return Phi, Gam


@functools.lru_cache(maxsize=8)
def _tril(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k, l = np.tril_indices(n)
    return k, l, k - l


#: Propagators of recently used (A_d, B_d, K): the single-stance modes repeat every solve.
_PROPAGATOR_CACHE: dict[tuple[bytes, bytes, int], tuple[np.ndarray, np.ndarray]] = {}


@dataclass(frozen=True)
class TailStructure:
    """Precomputed response of modes 2..N (they always last ``t_ss_s``).

    ``X[1:] = Mfree @ x_{2,1} + C z`` where ``x_{2,1}`` is the state at the
    start of mode 2 and ``C`` collects the effect of the inputs of modes
    2..N and of the footsteps. Built once by :class:`MPFC`; used by
    :func:`condense` to skip the generic recursion.

    With ``T = Mfree A_r`` the tail is ``X[1:] = T x_{1,K} + C z``, and
    ``x_{1,K} = Phi_0 x0 + g z_{u_1}`` depends on the solve only through mode
    1's ``g``. The cost rows of the tail (``Lw`` the knot weights' square
    roots) are then ``LC z + LT x_{1,K}``; their Gram blocks ``CC = LC' LC +
    P`` (``P`` the input and slack weights), ``CT = LC' LT`` and ``TT = LT' LT``
    are precomputed so condensing never forms the tail's cost rows.
    """

    Mfree: np.ndarray
    C: np.ndarray
    A_r: np.ndarray
    key: tuple[bytes, bytes, bytes, int, int, bool]
    T: np.ndarray | None = field(default=None, repr=False)
    LT: np.ndarray | None = field(default=None, repr=False)
    LC: np.ndarray | None = field(default=None, repr=False)
    CC: np.ndarray | None = field(default=None, repr=False)
    CT: np.ndarray | None = field(default=None, repr=False)
    TT: np.ndarray | None = field(default=None, repr=False)
    Lw: np.ndarray | None = field(default=None, repr=False)
    #: CoM position rows of the tail, (2, (N-1) K, 4) of ``T`` and (2, (N-1) K, nz) of ``C``.
    T_pos: np.ndarray | None = field(default=None, repr=False)
    C_pos: np.ndarray | None = field(default=None, repr=False)
    #: ``kron(I_{K-1}, Q1)``: the weight of mode 1's stacked knots 1..K-1 when they share one
    #: knot weight ``Q1`` and the last has none (else None), and the doubled Gram blocks
    #: ``CC + CC'``, ``2 CT``, ``2 LC'``, ``2 LT'``.
    W1: np.ndarray | None = field(default=None, repr=False)
    CC2: np.ndarray | None = field(default=None, repr=False)
    CT2: np.ndarray | None = field(default=None, repr=False)
    LC2T: np.ndarray | None = field(default=None, repr=False)
    LT2T: np.ndarray | None = field(default=None, repr=False)
    #: ``Lw[1:]`` as one (rows, 4) block per tail knot, for the reference's cost rows.
    static: dict[tuple[str, ...], _StaticRows] = field(default_factory=dict, repr=False,
                                                       compare=False)


def _layout(prob: MPFCProblem) -> tuple[int, int, np.ndarray, int | None]:
    """``(n_u, nz, p_cols, slack_col)`` of the condensed variable ``z``."""
    return _layout_of(prob.N, prob.K, prob.has_slack)


@functools.lru_cache(maxsize=16)
def _layout_of(N: int, K: int, has_slack: bool) -> tuple[int, int, np.ndarray, int | None]:  # noqa: N803
    S = N - 1
    n_u = N * (K - 1)
    n_p = 2 * S
    n_s = 1 if has_slack else 0
    p_cols = (n_u + np.arange(n_p)).reshape(S, 2) if S else np.zeros((0, 2), dtype=int)
    p_cols.setflags(write=False)
    return n_u, n_u + n_p + n_s, p_cols, (n_u + n_p if n_s else None)


def _states_generic(prob: MPFCProblem) -> tuple[np.ndarray, np.ndarray]:
    """``X0`` (N, K, 4) and ``Gx`` (N, K, 4, nz) with ``X = X0 + Gx z``, by recursion."""
    N, K = prob.N, prob.K
    _, nz, p_cols, _ = _layout(prob)
    X0 = np.empty((N, K, 4))
    Gx = np.zeros((N, K, 4, nz))
    # Mode-start state as an affine function of z: x = c0 + T z.
    c0 = prob.x0.copy()
    T = np.zeros((4, nz))
    dist = prob.Ed is not None and prob.r_d is not None
    for n in range(N):
        Phi, Gam = _propagators(prob.Ad[n], prob.Bd[n], K)
        X0[n] = Phi @ c0
        if dist:
            assert prob.Ed is not None
            # The constant disturbance as a fixed input: x_{k+1} = Ad x_k + Bd u_k + Ed,
            # so knot k gains sum_{j<k} Phi_j Ed.
            X0[n, 1:] += np.cumsum(Phi[:K - 1] @ prob.Ed[n], axis=0)
        Gx[n] = Phi @ T
        Gx[n, :, :, n * (K - 1):(n + 1) * (K - 1)] += Gam
        if n < N - 1:
            c0 = prob.A_r @ X0[n, K - 1]
            if dist:
                c0 += prob.r_d
            T = prob.A_r @ Gx[n, K - 1]
            T[:, p_cols[n]] += prob.B_r
            if n > 0:
                T[:, p_cols[n - 1]] -= prob.B_r
    return X0, Gx


def tail_structure(prob: MPFCProblem) -> TailStructure:
    """The :class:`TailStructure` of ``prob``'s modes 2..N."""
    N, K = prob.N, prob.K
    if N < 2:
        raise ValueError("tail_structure needs at least two modes")
    _, nz, p_cols, _ = _layout(prob)
    Phi, _ = _propagators(prob.Ad[1], prob.Bd[1], K)
    Mfree = np.empty((N - 1, K, 4, 4))
    start = np.eye(4)
    for n in range(N - 1):
        Mfree[n] = Phi @ start
        start = prob.A_r @ Mfree[n, K - 1]
    # Inputs of mode 1 and the initial state switched off: what is left is C.
    zero = MPFCProblem(
        params=prob.params, x0=np.zeros(4), sides=prob.sides, dt=prob.dt,
        Ad=np.concatenate([np.zeros((1, 4, 4)), prob.Ad[1:]]),
        Bd=np.concatenate([np.zeros((1, 4)), prob.Bd[1:]]), A_r=prob.A_r, B_r=prob.B_r,
        x_ref=prob.x_ref, p_ref=prob.p_ref, Q=prob.Q, Qf=prob.Qf, fh=prob.fh,
    )
    _, Gx = _states_generic(zero)
    key = (prob.Ad[1].tobytes(), prob.Bd[1].tobytes(), prob.A_r.tobytes() + prob.B_r.tobytes(),
           N, K, prob.has_slack)
    C = Gx[1:]
    T = Mfree @ prob.A_r
    Lw = prob.sqrt_weights()
    LT = (Lw[1:] @ T).reshape(-1, 4)
    LC = (Lw[1:] @ C).reshape(-1, nz)
    st = _static_rows(prob.params, prob.sides, N, K)
    CC = LC.T @ LC + st.P_diag
    CT = LC.T @ LT
    TT = LT.T @ LT
    T_pos = np.ascontiguousarray(T.reshape(-1, 4, 4)[:, :2].transpose(1, 0, 2))
    C_pos = np.ascontiguousarray(C.reshape(-1, 4, nz)[:, :2].transpose(1, 0, 2))
    L0 = Lw[0]
    uniform = bool(np.all(L0[: K - 1] == L0[0]) and not np.any(L0[K - 1]))
    Q1 = L0[0].T @ L0[0] if uniform else None
    CC2 = CC + CC.T
    CT2 = 2.0 * CT
    LC2T = np.ascontiguousarray(2.0 * LC.T)
    LT2T = np.ascontiguousarray(2.0 * LT.T)
    for a in (C, T, LT, LC, CC, CT, TT, T_pos, C_pos, CC2, CT2, LC2T, LT2T):
        a.setflags(write=False)
    W1 = None
    if Q1 is not None:
        W1 = np.kron(np.eye(K - 1), Q1)
        W1.setflags(write=False)
    return TailStructure(Mfree=Mfree, C=C, A_r=prob.A_r, key=key, T=T, LT=LT, LC=LC, CC=CC,
                         CT=CT, TT=TT, Lw=Lw, T_pos=T_pos, C_pos=C_pos, W1=W1, CC2=CC2,
                         CT2=CT2, LC2T=LC2T, LT2T=LT2T)


def _mode1_response(prob: MPFCProblem) -> tuple[np.ndarray, np.ndarray]:
    """``Phi0`` (K, 4, 4) and ``Gam0`` (K, 4, K-1) of mode 1 (``x_k = Phi0[k] x0 + Gam0[k] u``)."""
    K = prob.K
    if prob.phi0 is not None:
        Phi0 = prob.phi0
        # Gam0[k][:, l] = Ad0^(k-1-l) Bd0 for l < k, else 0: one gather from [0 ... 0, PB].
        PB = Phi0[:-1].reshape(-1, 4) @ prob.Bd[0]  # Ad0^i Bd0 stacked, (4 (K-1),)
        idx, zeros = _gamma_index(K)
        return Phi0, np.concatenate([zeros, PB]).take(idx)
    return _propagators(prob.Ad[0], prob.Bd[0], K, cache=False)


@functools.lru_cache(maxsize=8)
def _gamma_index(K: int) -> tuple[np.ndarray, np.ndarray]:
    """Index (K, 4, K-1) into ``[0 (4 (K-1)), PB (4 (K-1))]`` giving ``Gam0``, and the zeros."""
    k = np.arange(K)[:, None, None]
    i = np.arange(4)[None, :, None]
    ll = np.arange(K - 1)[None, None, :]
    idx = (k + K - 2 - ll) * 4 + i
    zeros = np.zeros(4 * (K - 1))
    idx.setflags(write=False)
    zeros.setflags(write=False)
    return idx, zeros


def _states_fast(prob: MPFCProblem, tail: TailStructure,
                 mode1: tuple[np.ndarray, np.ndarray] | None = None,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Same as :func:`_states_generic`, using the precomputed tail (modes 2..N)."""
    N, K = prob.N, prob.K
    nz = tail.C.shape[-1]
    Phi0, Gam0 = mode1 if mode1 is not None else _mode1_response(prob)
    X0 = np.empty((N, K, 4))
    Gx = np.empty((N, K, 4, nz))
    X0[0] = Phi0 @ prob.x0
    dr = prob.disturbance_response
    if dr is not None:
        X0[0] += dr[0]
    Gx[0] = 0.0
    Gx[0, :, :, : K - 1] = Gam0
    T = tail.T if tail.T is not None else tail.Mfree @ tail.A_r
    X0[1:] = T @ X0[0, K - 1]
    if dr is not None:
        X0[1:] += dr[1]
    Gx[1:] = tail.C
    Gx[1:, :, :, : K - 1] += T @ Gam0[K - 1]
    return X0, Gx


def _cost_fast(prob: MPFCProblem, tail: TailStructure, X0: np.ndarray,
               Gam0: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(H, f, r)`` of the condensed cost from the tail's precomputed Gram blocks.

    Equal to forming every cost row ``Lw (X0 + Gx z - x_ref)`` and its Gram
    matrix (as :func:`condense` does without them), at a fraction of the work.
    """
    assert tail.LT is not None and tail.LC is not None and tail.CC is not None
    assert tail.CT is not None and tail.TT is not None
    K = prob.K
    Lw = tail.Lw if tail.Lw is not None else prob.sqrt_weights()
    g = Gam0[K - 1]  # (4, K-1): effect of mode 1's inputs on its last state
    et = tail.LT @ X0[0, K - 1]
    if prob.x_ref_tail_w is not None:
        et -= prob.x_ref_tail_w
    else:
        et -= (Lw[1:] @ prob.x_ref[1:, ..., None]).reshape(-1)
    dr = prob.disturbance_response
    if dr is not None:
        # The tail's free response carries the disturbance's part not passed through x_{1,K}.
        et += (Lw[1:] @ dr[1][..., None]).reshape(-1)
    if tail.W1 is not None and tail.CC2 is not None:
        # Mode 1's knots 1..K-1 share the weight Q1 and its last knot has none (N > 1):
        # with Gd = [Gam0[1..K-1] stacked, d] (d the mode's free-response error), one Gram
        # Gd' kron(I, Q1) Gd holds Y0'Y0 = sum_k Gam0[k]' Q1 Gam0[k], Y0'e0 = sum_k Gam0[k]'
        # Q1 d_k and e0'e0 = sum d_k' Q1 d_k.
        Gd = np.empty((4 * (K - 1), K))
        Gd[:, : K - 1] = Gam0[: K - 1].reshape(-1, K - 1)
        Gd[:, K - 1] = (X0[0, : K - 1] - prob.x_ref[0, : K - 1]).reshape(-1)
        Mg = Gd.T @ (tail.W1 @ Gd)
        H = tail.CC2.copy()
        B1 = tail.CT2 @ g
        H[:, : K - 1] += B1
        H[: K - 1] += B1.T
        D = g.T @ (tail.TT @ g)
        D += Mg[: K - 1, : K - 1]
        H[: K - 1, : K - 1] += D
        H[: K - 1, : K - 1] += D.T
        f = tail.LC2T @ et
        f[: K - 1] += g.T @ (tail.LT2T @ et) + 2.0 * Mg[: K - 1, K - 1]
        return H, f, float(Mg[K - 1, K - 1]) + float(et @ et)
    Y0 = (Lw[0] @ Gam0).reshape(4 * K, K - 1)
    e0 = (Lw[0] @ (X0[0] - prob.x_ref[0])[..., None]).reshape(-1)
    half = tail.CC.copy()
    B1 = tail.CT @ g
    half[:, : K - 1] += B1
    half[: K - 1] += B1.T
    half[: K - 1, : K - 1] += g.T @ tail.TT @ g + Y0.T @ Y0
    H = half + half.T
    ft = tail.LC.T @ et
    ft[: K - 1] += g.T @ (tail.LT.T @ et) + Y0.T @ e0
    return H, 2.0 * ft, float(e0 @ e0 + et @ et)


@dataclass(frozen=True)
class _StaticRows:
    """Parts of the condensed QP that depend only on the parameters and the stance sides."""

    P_diag: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    lim: np.ndarray
    G_tail: np.ndarray
    bl_tail: np.ndarray
    bu_tail: np.ndarray
    bl_all: np.ndarray
    #: ``[lb; bl_all]``: the lower bounds of ``[z; G z]`` with the slack (no end-of-swing box).
    lower_all: np.ndarray
    #: CoM-box and no-crossing rows with the tail's constant part (set by ``_box_template``).
    G_box: np.ndarray | None = None


@functools.lru_cache(maxsize=32)
def _static_rows(par: MPFCParams, sides: tuple[str, ...], N: int, K: int) -> _StaticRows:
    S = N - 1
    n_u = N * (K - 1)
    n_p = 2 * S
    has_slack = par.com_box_slack_weight > 0
    nz = n_u + n_p + (1 if has_slack else 0)
    p_cols = (n_u + np.arange(n_p)).reshape(S, 2)
    slack_col = n_u + n_p if has_slack else None
    P_diag = np.zeros((nz, nz))
    P_diag[np.arange(n_u), np.arange(n_u)] = par.r_weight
    if slack_col is not None:
        P_diag[slack_col, slack_col] = par.com_box_slack_weight
    lb = np.full(nz, -INF)
    ub = np.full(nz, INF)
    lb[:n_u] = -par.ankle_torque_limit_nm
    ub[:n_u] = par.ankle_torque_limit_nm
    if slack_col is not None:
        lb[slack_col] = 0.0
    lim = np.repeat([par.com_x_limit_m, par.com_y_limit_m], N * K - 1)
    # No crossing: the step p_{j+1} - p_j lands on the swing foot's side.
    G_tail = np.zeros((S, nz))
    bl_tail = np.empty(S)
    bu_tail = np.empty(S)
    margin = par.no_crossing_margin_m
    for j in range(S):
        G_tail[j, p_cols[j][1]] = 1.0
        if j > 0:
            G_tail[j, p_cols[j - 1][1]] = -1.0
        if stance_sign(sides[j]) < 0:  # left stance: the right foot lands to the right
            bl_tail[j], bu_tail[j] = -INF, -margin
        else:
            bl_tail[j], bu_tail[j] = margin, INF
    if par.max_step_length_m is not None:
        # Step length: |x(p_{j+1} - p_j)| <= L, one two-sided row per step.
        L = float(par.max_step_length_m)
        G_len = np.zeros((S, nz))
        for j in range(S):
            G_len[j, p_cols[j][0]] = 1.0
            if j > 0:
                G_len[j, p_cols[j - 1][0]] = -1.0
        G_tail = np.concatenate([G_tail, G_len])
        bl_tail = np.concatenate([bl_tail, np.full(S, -L)])
        bu_tail = np.concatenate([bu_tail, np.full(S, L)])
    bl_all = np.concatenate([np.full(2 * lim.shape[0], -INF), bl_tail])
    lower_all = np.concatenate([lb, bl_all])
    out = _StaticRows(P_diag, lb, ub, lim, G_tail, bl_tail, bu_tail, bl_all, lower_all)
    for a in (P_diag, lb, ub, lim, G_tail, bl_tail, bu_tail, bl_all, lower_all):
        a.setflags(write=False)
    return out


def condense(prob: MPFCProblem, tail: TailStructure | None = None) -> Condensed:
    """Condense the dynamics of ``prob`` into a QP in ``z`` (see :class:`Condensed`).

    Parameters
    ----------
    prob : MPFCProblem
    tail : TailStructure, optional
        Precomputed modes 2..N (must come from a problem with the same
        parameters); without it the generic recursion runs.
    """
    par = prob.params
    N, K, S = prob.N, prob.K, prob.n_steps
    if tail is not None and N > 1 and tail.CC is not None and tail.C_pos is not None:
        return _condense_fast(prob, tail)
    n_u, nz, p_cols, slack_col = _layout(prob)
    st = _static_rows(par, prob.sides, N, K)
    if tail is not None and N > 1:
        X0, Gx = _states_fast(prob, tail)
    else:
        X0, Gx = _states_generic(prob)
    Lw = prob.sqrt_weights()
    Y = (Lw @ Gx).reshape(N * K * 4, nz)
    e = (Lw @ (X0 - prob.x_ref)[..., None]).reshape(-1)
    P = Y.T @ Y
    P += st.P_diag
    H = P + P.T
    f = 2.0 * (Y.T @ e)
    r = float(e @ e)

    lb, ub = st.lb.copy(), st.ub.copy()
    if S and prob.eos_center is not None:
        lb[p_cols[0]] = prob.eos_center - par.end_of_swing_box_m
        ub[p_cols[0]] = prob.eos_center + par.end_of_swing_box_m

    # CoM box on every knot except the fixed initial one (x rows, then y rows).
    g = Gx.reshape(N * K, 4, nz)[1:, :2, :].transpose(1, 0, 2).reshape(-1, nz)
    x0d = X0.reshape(N * K, 4)[1:, :2].T.reshape(-1)
    if slack_col is None:
        G = np.concatenate([g, st.G_tail])
        bl = np.concatenate([-st.lim - x0d, st.bl_tail])
        bu = np.concatenate([st.lim - x0d, st.bu_tail])
    else:
        G = np.concatenate([g, -g, st.G_tail])
        G[: 2 * g.shape[0], slack_col] = -1.0
        bl = st.bl_all
        bu = np.concatenate([st.lim - x0d, st.lim + x0d, st.bu_tail])
    miqp = _miqp(prob, H, f, r, lb, ub, G, bl, bu, p_cols)
    return Condensed(miqp=miqp, n_u=n_u, p_cols=p_cols, slack_col=slack_col, _X0=X0, _Gx=Gx)


def _miqp(prob: MPFCProblem, H: np.ndarray, f: np.ndarray, r: float, lb: np.ndarray,
          ub: np.ndarray, G: np.ndarray, bl: np.ndarray, bu: np.ndarray,
          p_cols: np.ndarray) -> CondensedMIQP:
    par = prob.params
    return CondensedMIQP(
        H=H, f=f, r=r, lb=lb, ub=ub, G=G, bl=bl, bu=bu,
        p_cols=p_cols,
        Fs=prob.fh.Fs, cs=prob.fh.cs, row_start=prob.fh.row_start,
        normal=prob.fh.normal, offset=prob.fh.offset,
        big_m=par.big_m, primal_tol=par.qp_primal_tol_m,
        corners_xy=prob.fh.corners, corners_ok=prob.fh.corners_ok,
        corner_source=prob.fh.corner_source,
    )


def _box_template(prob: MPFCProblem, tail: TailStructure, st: _StaticRows) -> _StaticRows:
    """``st`` with the CoM-box rows' constant part (the tail's ``C``) filled in (cached)."""
    hit = tail.static.get(prob.sides)
    if hit is not None:
        return hit
    assert tail.C_pos is not None
    N, K = prob.N, prob.K
    n_u, nz, p_cols, slack_col = _layout(prob)
    nb = N * K - 1
    gpos = np.zeros((2, nb, nz))
    gpos[:, K - 1:] = tail.C_pos
    g = gpos.reshape(2 * nb, nz)
    if slack_col is None:
        G = np.concatenate([g, st.G_tail])
    else:
        G = np.concatenate([g, -g, st.G_tail])
        G[: 4 * nb, slack_col] = -1.0
    G.setflags(write=False)
    out = dataclasses.replace(st, G_box=G)
    tail.static[prob.sides] = out
    return out


def _condense_fast(prob: MPFCProblem, tail: TailStructure) -> Condensed:
    """:func:`condense` with the precomputed tail: only mode 1 is formed per solve."""
    par = prob.params
    N, K, S = prob.N, prob.K, prob.n_steps
    n_u, nz, p_cols, slack_col = _layout(prob)
    st = tail.static.get(prob.sides)
    if st is None:
        st = _box_template(prob, tail, _static_rows(par, prob.sides, N, K))
    assert tail.T is not None and tail.T_pos is not None and st.G_box is not None
    Phi0, Gam0 = _mode1_response(prob)
    X1free = Phi0 @ prob.x0  # (K, 4)
    dr = prob.disturbance_response
    dtail = None
    if dr is not None:
        X1free += dr[0]
        dtail = dr[1].reshape(-1)
    x1K = X1free[K - 1]
    Xt_free = tail.T.reshape(-1, 4) @ x1K  # ((N-1) K 4,)
    if dtail is not None:
        Xt_free += dtail
    X0 = np.empty((N, K, 4))
    X0[0] = X1free
    X0[1:] = Xt_free.reshape(N - 1, K, 4)
    H, f, r = _cost_fast(prob, tail, X0, Gam0)

    lb, ub = st.lb, st.ub
    if S and prob.eos_center is not None:
        lb, ub = lb.copy(), ub.copy()
        lb[p_cols[0]] = prob.eos_center - par.end_of_swing_box_m
        ub[p_cols[0]] = prob.eos_center + par.end_of_swing_box_m

    # CoM box rows (x rows, then y rows, knots 2.. of the horizon): the tail's part is in
    # the template; mode 1's inputs act on mode 1's knots through Gam0 and on the tail's
    # through T g.
    nb = N * K - 1
    G = st.G_box.copy()
    gpos = G[: 2 * nb].reshape(2, nb, nz)
    gpos[:, : K - 1, : K - 1] = Gam0[1:, :2].transpose(1, 0, 2)
    gpos[:, K - 1:, : K - 1] = tail.T_pos @ Gam0[K - 1]
    pos = X0.reshape(N * K, 4)[1:, :2].T.reshape(-1)  # (2 nb,)
    if slack_col is None:
        bl = np.concatenate([-st.lim - pos, st.bl_tail])
        bu = np.concatenate([st.lim - pos, st.bu_tail])
        miqp = _miqp(prob, H, f, r, lb, ub, G, bl, bu, p_cols)
    else:
        np.negative(G[: 2 * nb, : K - 1], out=G[2 * nb: 4 * nb, : K - 1])
        bl = st.bl_all
        # The bounds of [z; G z] stacked (CondensedMIQP.bounds_all) are built here at once.
        upper_all = np.concatenate([ub, st.lim - pos, st.lim + pos, st.bu_tail])
        miqp = _miqp(prob, H, f, r, lb, ub, G, bl, upper_all[nz:], p_cols)
        miqp.set_bounds_all(
            st.lower_all if lb is st.lb else np.concatenate([lb, bl]), upper_all)
    return Condensed(miqp=miqp, n_u=n_u, p_cols=p_cols, slack_col=slack_col,
                     _parts=(X1free, Gam0, tail.T, tail.C, Xt_free), _dtail=dtail)


@dataclass(frozen=True)
class MPFCSolution:
    """Typed result of :meth:`MPFC.solve`; falsy when it holds no plan.

    Attributes
    ----------
    status : MPFCStatus
        ``OPTIMAL``; ``BUDGET`` (time/QP budget hit: the best incumbent, not
        proven optimal, or no plan at all when none was found yet);
        ``INFEASIBLE`` (no plan exists; see ``reason``). ``bool(result)``
        (:attr:`has_plan`) says whether the arrays hold a plan; without one
        they are NaN.
    reason : str
        Human-readable cause of the status.
    footsteps_stance : (N-1, 3) array
        Planned footsteps ``p_2 .. p_N`` in the stance frame (m).
    footsteps_world : (N-1, 3) array
        The same in ``odom``.
    ankle_torques_nm : (N, K-1) array
        Planned sagittal ankle torque per mode and knot interval.
    states : (N, K, 4) array
        Planned ALIP states; mode ``n`` is relative to its own stance foot.
    knot_times_s : (N, K) array
        Time of each knot from now (s); double stance sits between modes.
    chosen_foothold_ids : tuple of int
        ``foothold_id`` of the foothold of each future step.
    chosen_foothold_indices : tuple of int
        Index of that foothold in the list given to ``solve``.
    cost : float
        The paper's objective at the solution (``inf`` when infeasible).
    lower_bound : float
        Proven lower bound (equals ``cost`` within tolerance when optimal).
    solve_time_s : float
        Wall time of the whole ``solve`` call (injected clock): frame change,
        pruning, condensing and search.
    search_time_s : float
        The part spent in the branch-and-bound (QP set-up and solves).
    qp_count : int
        QPs solved by the branch-and-bound.
    node_count : int
        Branch-and-bound nodes expanded.
    n_footholds_used : int
        Footholds left after pruning.
    com_slack_m : float
        Value of the CoM-box slack (0 when the box holds).
    """

    status: MPFCStatus
    reason: str
    footsteps_stance: np.ndarray
    footsteps_world: np.ndarray
    ankle_torques_nm: np.ndarray
    states: np.ndarray
    knot_times_s: np.ndarray
    chosen_foothold_ids: tuple[int, ...]
    chosen_foothold_indices: tuple[int, ...]
    cost: float
    lower_bound: float
    solve_time_s: float
    search_time_s: float
    qp_count: int
    node_count: int
    n_footholds_used: int
    com_slack_m: float = 0.0
    problem: MPFCProblem | None = field(default=None, repr=False, compare=False)

    def __bool__(self) -> bool:
        return self.has_plan

    @property
    def has_plan(self) -> bool:
        """True when the result holds a plan (optimal, or the best incumbent of a budget stop)."""
        return math.isfinite(self.cost)

    @property
    def next_footstep_world(self) -> np.ndarray:
        """(3,) target of the swing foot in ``odom``.

        Raises
        ------
        ValueError
            With ``n_modes = 1`` (no future footstep is planned).
        """
        if self.footsteps_world.shape[0] == 0:
            raise ValueError("no future footstep is planned with n_modes = 1")
        return self.footsteps_world[0]

    @property
    def ankle_torque_now_nm(self) -> float:
        """Ankle torque to apply now (first planned input)."""
        return float(self.ankle_torques_nm[0, 0])


def _as_vector(name: str, value: npt.ArrayLike, n: int) -> np.ndarray:
    try:
        a = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric vector: {exc}") from exc
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {np.shape(value)}")
    if not all(map(math.isfinite, a.tolist())):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


@dataclass
class _Memory:
    stance_side: str
    stance_foot: np.ndarray
    footsteps_world: np.ndarray
    foothold_ids: tuple[int, ...]


class MPFC:
    """The MPFC: set up once from parameters, then :meth:`solve` each control tick.

    Parameters
    ----------
    params : MPFCParams
    clock : callable, optional
        Returns seconds (monotonic); used for ``solve_time_s`` and the time
        budget only. Defaults to ``time.perf_counter``.

    Examples
    --------
    >>> import numpy as np
    >>> from foothold_api.messages import ConvexFoothold
    >>> mpfc = MPFC(MPFCParams())
    >>> ground = ConvexFoothold.from_polygon(
    ...     [[-2, -2], [2, -2], [2, 2], [-2, 2]], normal=(0, 0, 1), offset=0.0)
    >>> x0 = mpfc.reference_state("left", v_des=(0.3, 0.0), t_remaining_s=0.32)
    >>> sol = mpfc.solve(x0, np.zeros(3), "left", [ground], (0.3, 0.0), 0.32)
    >>> sol.status.value, np.round(sol.next_footstep_world, 3).tolist()
    ('optimal', [0.126, -0.3, 0.0])
    """

    def __init__(self, params: MPFCParams | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self.params = params if params is not None else MPFCParams()
        self._clock = clock if clock is not None else time.perf_counter
        p = self.params
        self.alip = p.alip
        hold: ResetHold = "foh" if p.reset_hold == "foh" else "zoh"
        self._hold = hold
        self.reset_map = self.alip.reset_map(p.t_ds_s, hold)
        self.dt_ss = p.t_ss_s / (p.n_knots - 1)
        self.Ad_ss, Bd = self.alip.discretize(self.dt_ss)
        self.Bd_ss = Bd[:, 0]
        self.Q = np.diag(np.asarray(p.q_diag, dtype=float))
        A_s, B_s = self.alip.step_to_step(p.t_ss_s, p.t_ds_s, hold)
        self._s2s = (A_s, B_s, scipy.linalg.lu_factor(np.eye(4) - A_s @ A_s))
        self._phi_ss = self.alip.expm(self.dt_ss * np.arange(p.n_knots, dtype=float))
        # Terminal cost: Riccati solution of the step-to-step system (ANCHOR_FACTS).
        self.Qf = scipy.linalg.solve_discrete_are(
            A_s, B_s, self.Q, p.terminal_step_weight * np.eye(2)
        )
        self.Qf = 0.5 * (self.Qf + self.Qf.T)
        self._sqrt_w = np.zeros((p.n_modes, p.n_knots, 4, 4))
        self._sqrt_w[:, : p.n_knots - 1] = np.linalg.cholesky(self.Q).T
        self._sqrt_w[-1, -1] = np.linalg.cholesky(self.Qf).T
        self._orbit_cache: dict[tuple[float, float], ReferenceOrbit] = {}
        self._knot_index = np.arange(p.n_knots, dtype=float)
        self._B_r_xy = self.reset_map.B_r[:, :2].copy()
        self._B_r_xy.setflags(write=False)
        self._Ad_template = np.empty((p.n_modes, 4, 4))
        self._Ad_template[1:] = self.Ad_ss
        self._Bd_template = np.empty((p.n_modes, 4))
        self._Bd_template[1:] = self.Bd_ss
        self._ref_maps = {side: self._reference_maps(side) for side in ("left", "right")}
        self._eye_a = np.stack([_EYE4.reshape(-1), self.alip.A.reshape(-1)])
        self._a_col4 = self.alip.A[:, 3].copy()
        self._dt_template = np.full(p.n_modes, self.dt_ss)
        for a in (self._eye_a, self._a_col4, self._dt_template):
            a.setflags(write=False)
        # Knot times of modes 2..N relative to the end of mode 1 (row 0 is overwritten).
        mode = np.arange(p.n_modes, dtype=float)[:, None]
        self._knot_times_tail = ((mode - 1.0) * (p.t_ss_s + p.t_ds_s) + p.t_ds_s
                                 + self.dt_ss * self._knot_index)
        self._knot_times_tail.setflags(write=False)
        self._memory: _Memory | None = None
        self._tail: TailStructure | None = None
        self._stack_cache: tuple[tuple[int, ...], tuple[ConvexFoothold, ...],
                                 StackedFootholds] | None = None
        # Set-up work done once here rather than in the first solve: the response of
        # modes 2..N and the static rows of both stance sides.
        for side in ("left", "right"):
            dummy = self.build_problem(np.zeros(4), np.zeros(3), side, [], (0.0, 0.0), p.t_ss_s)
            if self._tail is None and dummy.N > 1:
                self._tail = tail_structure(dummy)
            condense(dummy, self._tail)

    def reset(self) -> None:
        """Forget the previous solve (warm start and end-of-swing box)."""
        self._memory = None

    def reference_orbit(self, v_des: npt.ArrayLike) -> ReferenceOrbit:
        """Period-2 reference orbit for ``v_des`` (2,) m/s (cached)."""
        v = _as_vector("v_des", v_des, 2)
        key = (float(v[0]), float(v[1]))
        orb = self._orbit_cache.get(key)
        if orb is None:
            orb = self._orbit(v)
            if len(self._orbit_cache) > 64:
                self._orbit_cache.clear()
            self._orbit_cache[key] = orb
        return orb

    def _orbit(self, v: np.ndarray) -> ReferenceOrbit:
        """:meth:`AlipModel.reference_orbit` with the step-to-step map precomputed."""
        p = self.params
        A_s, B_s, lhs_lu = self._s2s
        T = p.t_ss_s + p.t_ds_s
        w = p.stance_width_m
        u_left = np.array([v[0] * T, -w + v[1] * T])
        u_right = np.array([v[0] * T, w + v[1] * T])
        x_left = scipy.linalg.lu_solve(lhs_lu, A_s @ (B_s @ u_left) + B_s @ u_right)
        x_right = A_s @ x_left + B_s @ u_left
        return ReferenceOrbit(x_left=x_left, x_right=x_right,
                              step_from_left=np.append(u_left, 0.0),
                              step_from_right=np.append(u_right, 0.0))

    def reference_state(self, stance_side: str, v_des: npt.ArrayLike,
                        t_remaining_s: float) -> np.ndarray:
        """Reference ALIP state (4,) ``t_ss_s - t_remaining_s`` into a ``stance_side`` stance."""
        orb = self.reference_orbit(v_des)
        t = self.params.t_ss_s - float(t_remaining_s)
        return self.alip.expm(t) @ orb.start_state(stance_side)

    def build_problem(
        self,
        x0: npt.ArrayLike,
        stance_foot: npt.ArrayLike,
        stance_side: str,
        footholds: Sequence[ConvexFoothold],
        v_des: npt.ArrayLike,
        t_remaining_s: float,
        *,
        yaw_rad: float = 0.0,
        disturbance_moment_nm: tuple[float, float] = (0.0, 0.0),
    ) -> MPFCProblem:
        """The stance-frame problem :meth:`solve` would solve (for other backends).

        Same arguments as :meth:`solve`. Uses (does not change) the memory of
        the previous solve for pruning and the end-of-swing box.
        """
        return self._build(x0, stance_foot, stance_side, footholds, v_des, t_remaining_s,
                           yaw_rad, disturbance_moment_nm)[0]

    def _build(
        self,
        x0: npt.ArrayLike,
        stance_foot: npt.ArrayLike,
        stance_side: str,
        footholds: Sequence[ConvexFoothold],
        v_des: npt.ArrayLike,
        t_remaining_s: float,
        yaw_rad: float,
        disturbance_moment_nm: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[MPFCProblem, np.ndarray, np.ndarray]:
        """:meth:`build_problem`, also returning the stance foot (3,) and the yaw rotation."""
        p = self.params
        x0v = _as_vector("x0", x0, 4)
        foot = _as_vector("stance_foot", stance_foot, 3)
        stance_sign(stance_side)
        v = _as_vector("v_des", v_des, 2)
        yaw = float(yaw_rad)
        if not math.isfinite(yaw):
            raise ValueError(f"yaw_rad must be finite, got {yaw_rad!r}")
        t_rem = float(t_remaining_s)
        if not (math.isfinite(t_rem) and -1e-9 <= t_rem <= p.t_ss_s + 1e-9):
            raise ValueError(f"t_remaining_s must be in [0, {p.t_ss_s}], got {t_remaining_s!r}")
        t_rem = min(max(t_rem, 0.0), p.t_ss_s)
        dist = _as_vector("disturbance_moment_nm", disturbance_moment_nm, 2)
        stacked = self._stacked(footholds)

        N, K = p.n_modes, p.n_knots
        # The reference is affine in v: one product with the precomputed maps gives the
        # mode-1 start state and its image under A, the tail's states and the footsteps.
        sides, ref_map = self._ref_maps[stance_side]
        vx, vy = v.tolist()
        ref = ref_map @ np.array((vx, vy, 1.0))
        n_tail = (N - 1) * K * 4
        dt0 = t_rem / (K - 1)
        # Mode 1 in closed form: expm(A t) = cosh(w t) I + sinh(w t) / w A (A A = w^2 I), at
        # the knot times (for Phi0) and at the reference's times t_ss - t_rem + t (x_ref[0]).
        w = self.alip.omega
        # (2 K scalars: math.cosh / math.sinh and one array beat five small ufunc calls.)
        t_off = p.t_ss_s - t_rem
        tt = [k * dt0 * w for k in range(K)] + [(k * dt0 + t_off) * w for k in range(K)]
        cs = np.array([(math.cosh(x), math.sinh(x) / w) for x in tt])
        phi0 = (cs[:K] @ self._eye_a).reshape(K, 4, 4)  # Ad0^k
        x_ref = np.empty((N, K, 4))
        x_ref[0] = cs[K:] @ ref[:8].reshape(2, 4)
        x_ref[1:] = ref[8:8 + n_tail].reshape(N - 1, K, 4)
        n_ref = 8 + n_tail + 3 * (N - 1)
        p_ref = ref[8 + n_tail:n_ref].reshape(N - 1, 3)
        Ad = self._Ad_template.copy()
        Ad[0] = phi0[1]
        # B_d = A^-1 (A_d - I) B with B = e_4: (cosh - 1) / w^2 A e_4 + sinh / w e_4.
        c1, s1 = cs[1].tolist()
        Bd = self._Bd_template.copy()
        Bd[0] = self._a_col4 * ((c1 - 1.0) / (w * w))
        Bd[0, 3] += s1
        dt = self._dt_template.copy()
        dt[0] = dt0

        R = rot_z(yaw)
        mem = self._same_stance_memory(stance_side, foot)
        eos = None
        if mem is not None:
            prev_next = R.T @ (mem.footsteps_world[0] - foot)
            anchor = prev_next[:2]
            if t_rem <= p.end_of_swing_time_s and N > 1:
                eos = prev_next[:2].copy()
        else:
            anchor = p_ref[0, :2] if N > 1 else np.zeros(2)
        kept = _select(footholds, foot, R, anchor, p.reach_radius_m, p.max_footholds,
                       stacked, need_distances=False)[0]
        d_nm = Ed = r_d = None
        if dist.any():
            # A known constant moment: E d = (0, 0, d_lateral, d_sagittal) enters like the
            # ankle torque (B = e_4), discretised the same way per knot interval, and over
            # double stance (the reset map's free part) as A^-1 (A_r - I) E d.
            Ecol = np.array([0.0, 0.0, dist[1], dist[0]])
            Ainv = self.alip.A_inv()
            Ed = (Ad - _EYE4) @ (Ainv @ Ecol)
            r_d = Ainv @ ((self.reset_map.A_r - _EYE4) @ Ecol)
            d_nm = dist
        prob = MPFCProblem(
            params=p, x0=x0v, sides=sides, dt=dt, Ad=Ad, Bd=Bd,
            A_r=self.reset_map.A_r, B_r=self._B_r_xy,
            x_ref=x_ref, p_ref=p_ref, Q=self.Q, Qf=self.Qf, fh=kept, eos_center=eos,
            sqrt_w=self._sqrt_w, phi0=phi0, x_ref_tail_w=ref[n_ref:],
            disturbance_nm=d_nm, Ed=Ed, r_d=r_d,
        )
        return prob, foot, R

    def _reference_maps(self, stance_side: str) -> tuple[tuple[str, ...], np.ndarray]:
        """The reference as one linear map of ``(v_x, v_y, 1)``.

        Rows: the mode-1 start state ``x_s`` (4), ``A x_s`` (4), the reference
        states of modes 2..N ((N-1) K 4), the reference footsteps ((N-1) 3) and
        the tail's reference states through their cost rows ``Lw x_ref`` ((N-1)
        K 4).

        The orbit solves a linear system whose right-hand side is affine in
        ``v`` (the step vectors are), so evaluating at ``v = 0`` and the two
        unit velocities gives the maps exactly (up to rounding).
        """
        p = self.params
        N = p.n_modes
        other = "right" if stance_side == "left" else "left"
        sides = tuple(stance_side if n % 2 == 0 else other for n in range(N))
        parts = []
        for v in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
            orb = self._orbit(np.array(v))
            tail = np.stack([self._phi_ss @ orb.start_state(sides[n]) for n in range(1, N)]) \
                if N > 1 else np.zeros((0, p.n_knots, 4))
            p_ref = np.cumsum([orb.step(sides[j]) for j in range(N - 1)], axis=0) if N > 1 \
                else np.zeros((0, 3))
            parts.append((orb.start_state(sides[0]), tail, np.asarray(p_ref, dtype=float)))
        # Rows: the mode-1 start state x_s, A x_s, the tail's reference states, the footsteps,
        # the tail's reference states weighted by their cost rows (Lw x_ref, for condensing).
        Lw = self._sqrt_w[1:]
        flat = [np.concatenate([part[0], self.alip.A @ part[0], part[1].reshape(-1),
                                part[2].reshape(-1), (Lw @ part[1][..., None]).reshape(-1)])
                for part in parts]
        c, ex, ey = flat
        m = np.stack([ex - c, ey - c, c], axis=-1)
        m.setflags(write=False)
        return sides, m

    def _stacked(self, footholds: Sequence[ConvexFoothold]) -> StackedFootholds | None:
        """Stacked footholds, reused while the caller passes the same foothold objects."""
        if not footholds:
            return None
        key = tuple(map(id, footholds))
        hit = self._stack_cache
        if hit is not None and hit[0] == key:
            return hit[2]
        if not all(isinstance(f, ConvexFoothold) for f in footholds):
            raise TypeError("footholds must be foothold_api.messages.ConvexFoothold objects")
        stacked = stack_footholds(footholds)
        # Keep the objects referenced so their ids cannot be reused while cached.
        self._stack_cache = (key, tuple(footholds), stacked)
        return stacked

    def _same_stance_memory(self, stance_side: str, foot: np.ndarray) -> _Memory | None:
        m = self._memory
        if m is None or m.stance_side != stance_side:
            return None
        if math.dist(m.stance_foot.tolist(), foot.tolist()) > 0.05:
            return None
        return m

    def _first_guess(self, prob: MPFCProblem, stance_side: str,
                     foot: np.ndarray) -> tuple[int, ...] | None:
        m = self._memory
        if m is None or prob.n_steps == 0:
            return None
        ids = m.foothold_ids
        if self._same_stance_memory(stance_side, foot) is None:
            # The stance has switched: shift the previous plan by one step.
            ids = ids[1:] + ids[-1:]
        index = {int(fid): i for i, fid in enumerate(prob.fh.foothold_id)}
        guess = tuple(index.get(fid, -1) for fid in ids[: prob.n_steps])
        if len(guess) != prob.n_steps or min(guess) < 0:
            return None
        return guess

    def solve(
        self,
        x0: npt.ArrayLike,
        stance_foot: npt.ArrayLike,
        stance_side: str,
        footholds: Sequence[ConvexFoothold],
        v_des: npt.ArrayLike,
        t_remaining_s: float,
        *,
        yaw_rad: float = 0.0,
        disturbance_moment_nm: tuple[float, float] = (0.0, 0.0),
    ) -> MPFCSolution:
        """Plan footsteps and ankle torques.

        Parameters
        ----------
        x0 : (4,) array_like
            ALIP state in the stance frame (see the module docstring).
        stance_foot : (3,) array_like
            Stance contact point in ``odom`` (m).
        stance_side : {"left", "right"}
        footholds : sequence of ConvexFoothold
            Candidate footholds in ``odom``.
        v_des : (2,) array_like
            Desired velocity in the yaw frame (m/s).
        t_remaining_s : float
            Time left in the current single stance, in ``[0, t_ss_s]``.
        yaw_rad : float, keyword-only
            Yaw of the yaw frame in ``odom``.
        disturbance_moment_nm : (2,) array_like, keyword-only
            Known constant moments ``(d_sagittal, d_lateral)`` (N m) in the
            prediction of every mode: ``dL_y/dt = m g x + u + d_sagittal`` and
            ``dL_x/dt = -m g y + d_lateral`` (yaw-frame axes), in single and
            double stance. ``(0, 0)``: the paper's model, bit for bit.

        Returns
        -------
        MPFCSolution
            Falsy (``status`` INFEASIBLE, with ``reason``) when no plan exists.

        Raises
        ------
        ValueError
            On malformed input (shapes, NaN, stance side, time out of range).
        TypeError
            If ``footholds`` holds something other than ``ConvexFoothold``.
        """
        t_start = self._clock()
        p = self.params
        prob, foot, R = self._build(x0, stance_foot, stance_side, footholds, v_des,
                                    t_remaining_s, yaw_rad, disturbance_moment_nm)
        if self._tail is None and prob.N > 1:
            self._tail = tail_structure(prob)
        cond = condense(prob, self._tail)
        guess = self._first_guess(prob, stance_side, foot)
        deadline = t_start + p.time_budget_s if p.time_budget_s > 0 else None
        out_of_time = (lambda: self._clock() >= deadline) if deadline is not None else None
        t_search = self._clock()
        res = solve_bnb(cond.miqp, first_guess=guess, rel_tol=p.bnb_rel_tol,
                        max_qps=p.max_qps or None, out_of_time=out_of_time)
        search_s = self._clock() - t_search
        N, K, S = prob.N, prob.K, prob.n_steps
        knot_times = self._knot_times(prob)
        if res.z is None:
            if prob.fh.n == 0 and S > 0:
                reason = (f"no foothold within {p.reach_radius_m} m of the planned next "
                          f"footstep (of {len(footholds)} given)")
            else:
                reason = res.reason
            if res.status == "budget":
                status = MPFCStatus.BUDGET
                log.warning("MPFC budget hit without a plan after %d QPs", res.qp_count)
            else:
                status = MPFCStatus.INFEASIBLE
                log.info("MPFC infeasible: %s", reason)
            return MPFCSolution(
                status=status, reason=reason,
                footsteps_stance=np.full((S, 3), np.nan), footsteps_world=np.full((S, 3), np.nan),
                ankle_torques_nm=np.full((N, K - 1), np.nan), states=np.full((N, K, 4), np.nan),
                knot_times_s=knot_times, chosen_foothold_ids=(), chosen_foothold_indices=(),
                cost=float("inf"), lower_bound=res.lower_bound,
                solve_time_s=self._clock() - t_start, search_time_s=search_s,
                qp_count=res.qp_count,
                node_count=res.node_count, n_footholds_used=prob.fh.n, problem=prob,
            )
        z = res.z
        assert res.assignment is not None
        states = cond.states(z)
        torques = z[: cond.n_u].reshape(N, K - 1)
        # Footstep heights on the chosen planes, in plain floats (S is small).
        zl = z.tolist()
        nrm, off = prob.fh.normal.tolist(), prob.fh.offset.tolist()
        pcl = cond.p_cols.tolist()
        rows = []
        for j, a in enumerate(res.assignment):
            x, y = zl[pcl[j][0]], zl[pcl[j][1]]
            na = nrm[a]
            rows.append((x, y, (off[a] - na[0] * x - na[1] * y) / na[2]))
        steps = np.array(rows, dtype=float).reshape(S, 3)
        world = steps @ R.T
        world += foot
        fid, src = prob.fh.foothold_id.tolist(), prob.fh.source_index.tolist()
        ids = tuple(fid[a] for a in res.assignment)
        idx = tuple(src[a] for a in res.assignment)
        slack = zl[cond.slack_col] if cond.slack_col is not None else 0.0
        status = MPFCStatus.OPTIMAL if res.status == "optimal" else MPFCStatus.BUDGET
        if status is MPFCStatus.BUDGET:
            log.warning("MPFC budget hit after %d QPs: %s", res.qp_count, res.reason)
        self._memory = _Memory(stance_side, foot, world.copy(), ids)
        return MPFCSolution(
            status=status, reason=res.reason, footsteps_stance=steps, footsteps_world=world,
            ankle_torques_nm=torques, states=states, knot_times_s=knot_times,
            chosen_foothold_ids=ids, chosen_foothold_indices=idx, cost=res.cost,
            lower_bound=res.lower_bound, solve_time_s=self._clock() - t_start,
            search_time_s=search_s,
            qp_count=res.qp_count, node_count=res.node_count,
            n_footholds_used=prob.fh.n, com_slack_m=slack, problem=prob,
        )

    def _knot_times(self, prob: MPFCProblem) -> np.ndarray:
        """Knot times (N, K) from now: mode 1 over ``dt[0]``, then the fixed modes shifted."""
        out = self._knot_times_tail + prob.dt[0] * (self.params.n_knots - 1)
        out[0] = prob.dt[0] * self._knot_index
        return out
