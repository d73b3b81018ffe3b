"""Exact best-first branch-and-bound for the condensed MPFC MIQP.

The MPFC of Acosta & Posa 2023 (eq. ``mpfc``) has continuous variables and,
per future footstep, one binary per foothold with exactly one chosen. After
the dynamics are condensed away (``controller_client.mpfc``), the problem is

    minimise    1/2 z' H z + f' z + r
    subject to  lb <= z <= ub,  bl <= G z <= bu                 (general rows)
                for every future step j with chosen foothold a_j:
                    F_{a_j} p_j <= c_{a_j},  p_j^z = plane_{a_j}(p_j^xy)
                    every other foothold i relaxed by M (eq. ``bigM``)

with ``p_j = z[p_cols[j]]`` the step's xy position. A binary assignment is a
tuple ``a`` of foothold indices, one per future step. The height ``p_j^z``
enters neither the cost nor the dynamics (the ALIP height is constant), only
the plane equalities; it is therefore eliminated: ``p_j^z`` equals the chosen
plane's height at ``p_j^xy``, and the relaxed plane rows of the other
footholds become rows in ``p_j^xy``.

Algorithm
---------
* A node fixes the footholds of some steps. Its bound is the QP with the
  foothold rows of the assigned steps only (those of unassigned steps are
  dropped, so it is a relaxation of every completion of the node).
* The root QP is first tried through its unconstrained minimiser ``-H^-1 f``
  (exact whenever that point is feasible, common on easy terrain; ``H`` is
  factorised once per solve, ``H = U'U``). Its children are then solved
  without DAQP by projecting the step onto the foothold in the ``S_j``
  metric whenever the result meets the general rows
  (:func:`_child_by_projection`: exact, with the child QP's multipliers).
* If a node's QP solution already puts every unassigned step inside some
  foothold (and satisfies every big-M row), it is feasible for the MIQP at
  the node's bound: it closes the node and becomes the incumbent when better.
* Otherwise the node branches on the unassigned step farthest (in cost) from
  every foothold. Children are not solved when created: each gets the key
  ``bound + delta_i``, a valid lower bound on its QP. With ``z*`` optimal for
  the parent, ``f(z) - f(z*) >= 1/2 (z - z*)' H (z - z*)`` for every
  parent-feasible ``z`` (first-order optimality); minimised over ``z`` with
  the step in the half-space ``a' p <= c`` of a row of polygon ``i`` this is
  ``1/2 max(0, a' p_j* - c)^2 / (a' S_j a)`` with ``S_j = E_j H^-1 E_j'``,
  and ``delta_i`` is the largest over the polygon's rows. When the parent
  was solved by DAQP, each row also gets a dual bound from the parent's
  active rows and multipliers (``_Geometry._dual_rows``): the parent's
  active set held as equalities makes moving the step far dearer when the
  CoM box (its slack) is active, and the multipliers' signs limit how far
  that holds. The larger bound is the key. A node's children are one
  sibling group in the queue (sorted by key, built lazily), so far
  footholds are pruned without ever solving their QP; a child no point of
  its polygon can satisfy (no crossing, end-of-swing box) is rejected by
  DAQP with one QP when popped.
* The first guess (the previous solve's assignment) is solved as a leaf
  once the search has processed one node without finding an incumbent.
* Nodes are expanded best first; the search stops when the smallest key is
  no better than the incumbent (relative tolerance ``rel_tol``): the
  incumbent is then optimal.
* Leaves (all steps assigned) first solve without the big-M rows of the
  unchosen footholds; when the solution violates one (it needs a foothold
  about ``M`` metres away), the leaf is solved again with all of them, so
  leaves are always exact.

QPs are solved with DAQP (a dual active-set solver) through one
``daqp.Model`` per solve that holds every foothold row, in the whitened
coordinates ``w = U (z + H^-1 f)`` (Hessian ``I``: DAQP's cheap diagonal
set-up; the same LDP, multipliers and objective); a node switches rows
on and off through DAQP's ``IMMUTABLE`` sense flag (an inactive immutable
row is never added to the working set) and starts from its parent's working set
(warm start; a child only adds rows, so the parent's active set stays
valid), and stops as soon as its dual objective, a lower bound on the QP's
optimum, passes the incumbent (``fval_bound``). DAQP's own mixed-binary
mode is not used: it returned wrong "optimal" answers on this problem
(ANCHOR_FACTS, "Measured here").
"""

from __future__ import annotations

import functools
import heapq
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import daqp
import numpy as np
from scipy.linalg.lapack import dposv as _dposv
from scipy.linalg.lapack import dtrtri as _dtrtri

__all__ = ["CondensedMIQP", "BnBResult", "solve_bnb", "solve_assignment", "INF",
           "corners_from_halfspaces"]

log = logging.getLogger(__name__)

#: DAQP treats bounds at or beyond this magnitude as infinite.
INF = 1e30

#: DAQP exit flags that mean "solved" (1 optimal, 2 soft-optimal).
_DAQP_OK = (1, 2)
#: DAQP exit flag for a primal infeasible QP.
_DAQP_INFEASIBLE = -1
#: DAQP ``sense`` flag of a constraint whose working-set state is fixed.
_DAQP_IMMUTABLE = 4

# Reductions as ufunc methods: ``ndarray.max`` goes through numpy's Python-level wrappers,
# which cost more than the reduction on these small arrays.
_max = np.maximum.reduce
_min = np.minimum.reduce


def _next_in_group(starts: np.ndarray) -> np.ndarray:
    """For stacked groups ``starts[i]:starts[i+1]``, the cyclic next index of each item."""
    n = int(starts[-1])
    nxt = np.arange(1, n + 1)
    nxt[starts[1:] - 1] = starts[:-1]
    return nxt


def corners_from_halfspaces(
    F: np.ndarray, c: np.ndarray, row_start: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Corners of convex polygons given as cycles of edge half-spaces.

    Corner ``r`` is the intersection of row ``r`` with the next row of the
    same polygon. ``ok[i]`` is False when polygon ``i``'s rows are not such a
    cycle (a corner is undefined or violates one of the polygon's rows); its
    corners must then not be used.

    Parameters
    ----------
    F : (sum m_i, 2) array
        Unit rows, ``F p <= c`` inside, stacked per polygon.
    c : (sum m_i,) array
    row_start : (nf + 1,) int array

    Returns
    -------
    V : (sum m_i, 2) array
    ok : (nf,) bool array
    """
    nf = row_start.shape[0] - 1
    if nf == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)
    nxt = _next_in_group(row_start)
    a, b = F, F[nxt]
    det = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    good = np.abs(det) > 1e-9
    safe = np.where(good, det, 1.0)
    ca, cb = c, c[nxt]
    V = np.column_stack([(b[:, 1] * ca - a[:, 1] * cb) / safe,
                         (-b[:, 0] * ca + a[:, 0] * cb) / safe])
    owner = np.repeat(np.arange(nf), np.diff(row_start))
    slack = np.where(owner[:, None] == owner[None, :], F @ V.T - c[:, None], -np.inf).max(axis=0)
    ok = np.logical_and.reduceat(good & (slack <= 1e-9), row_start[:-1])
    return V, ok


@functools.lru_cache(maxsize=8)
def _upper_mask(n: int) -> np.ndarray:
    """(n, n) float mask of the upper triangle (diagonal included) (cached)."""
    m = np.triu(np.ones((n, n)))
    m.setflags(write=False)
    return m


@functools.lru_cache(maxsize=8)
def _identity(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(I (n, n), 0 (n,))``: the whitened node QPs' Hessian and linear term (cached)."""
    return np.eye(n), np.zeros(n)


@functools.lru_cache(maxsize=16)
def _selector_cached(nz: int, cols: tuple[int, ...]) -> np.ndarray:
    out = np.zeros((nz, 1 + len(cols)))
    out[list(cols), 1 + np.arange(len(cols))] = 1.0
    out.setflags(write=False)
    return out


def _selector(nz: int, p_cols: np.ndarray) -> np.ndarray:
    """``[0, E]`` (nz, 1 + 2S) with ``E`` selecting the footstep columns (cached)."""
    return _selector_cached(nz, tuple(p_cols.reshape(-1).tolist()))


@dataclass
class CondensedMIQP:
    """Condensed MPFC MIQP data (see the module docstring).

    Attributes
    ----------
    H : (nz, nz) array
        Positive-definite Hessian (objective ``1/2 z' H z + f' z + r``).
    f : (nz,) array
    r : float
        Constant term, so the objective equals the paper's cost.
    lb, ub : (nz,) arrays
        Simple bounds (``+-INF`` where absent).
    G : (mg, nz) array
        General rows (CoM box, no crossing).
    bl, bu : (mg,) arrays
    p_cols : (S, 2) int array
        Columns of ``z`` holding the xy position of each future step.
    Fs : (sum m_i, 2) array
        Every foothold's half-spaces (unit rows) stacked, stance frame.
    cs : (sum m_i,) array
    row_start : (nf + 1,) int array
        Rows of foothold ``i`` are ``row_start[i]:row_start[i + 1]``.
    normal : (nf, 3) array
        Foothold plane unit normals (``normal . p = offset``).
    offset : (nf,) array
    big_m : float
        The big-M constant of eq. ``bigM`` (m).
    primal_tol : float
        Feasibility tolerance of DAQP and of the containment tests (m).
    corners_xy, corners_ok : arrays, optional
        :func:`corners_from_halfspaces` of the footholds, when already known.
    corner_source : callable, optional
        Returns ``(corners_xy, corners_ok)`` on demand (used when they are not given).
    """

    H: np.ndarray
    f: np.ndarray
    r: float
    lb: np.ndarray
    ub: np.ndarray
    G: np.ndarray
    bl: np.ndarray
    bu: np.ndarray
    p_cols: np.ndarray
    Fs: np.ndarray
    cs: np.ndarray
    row_start: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    big_m: float = 10.0
    primal_tol: float = 1e-9
    corners_xy: np.ndarray | None = None
    corners_ok: np.ndarray | None = None
    corner_source: Callable[[], tuple[np.ndarray, np.ndarray]] | None = field(
        default=None, repr=False)
    _rows: dict[str, np.ndarray] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        rs = self.row_start.tolist()
        nf = len(rs) - 1
        if (self.Fs.shape != (rs[-1], 2) or self.cs.shape != (self.Fs.shape[0],)
                or self.normal.shape != (nf, 3) or self.offset.shape != (nf,)
                or any(b <= a for a, b in zip(rs[:-1], rs[1:], strict=True))):
            raise ValueError("CondensedMIQP: foothold arrays do not match")
        self._row_start_list = rs
        self._lists: tuple[list[list[float]], list[float], list[list[int]]] | None = None
        self._fc_lists: tuple[list[list[float]], list[float]] | None = None

    @property
    def F(self) -> list[np.ndarray]:
        """Half-space rows of each foothold (views)."""
        rs = self.row_start.tolist()
        return [self.Fs[rs[i]:rs[i + 1]] for i in range(self.n_footholds)]

    @property
    def c(self) -> list[np.ndarray]:
        """Half-space offsets of each foothold (views)."""
        rs = self.row_start.tolist()
        return [self.cs[rs[i]:rs[i + 1]] for i in range(self.n_footholds)]

    @property
    def n_steps(self) -> int:
        """Number of future footsteps ``S``."""
        return int(self.p_cols.shape[0])

    @property
    def n_footholds(self) -> int:
        """Number of footholds (after pruning)."""
        return int(self.row_start.shape[0] - 1)

    @property
    def nz(self) -> int:
        """Number of condensed decision variables."""
        return int(self.H.shape[0])

    def foothold_lists(self) -> tuple[list[list[float]], list[float]]:
        """``Fs`` and ``cs`` as Python lists (cached; for the small per-polygon loops)."""
        if self._fc_lists is None:
            self._fc_lists = (self.Fs.tolist(), self.cs.tolist())
        return self._fc_lists

    def foothold_row_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """All foothold rows ``F_i p_j <= c_i``, step-major then foothold.

        Returns
        -------
        rows : (S * sum m_i, nz) array
            Rows of step ``j``, foothold ``i`` are
            ``j * sum m + row_start[i] : j * sum m + row_start[i + 1]``.
        rhs : (S * sum m_i,) array
        """
        if "rows" not in self._rows:
            mt = self.Fs.shape[0]
            rows = np.zeros((self.n_steps, mt, self.nz))
            for j in range(self.n_steps):
                rows[j][:, self.p_cols[j]] = self.Fs
            self._rows["rows"] = rows.reshape(self.n_steps * mt, self.nz)
            self._rows["rhs"] = np.tile(self.cs, self.n_steps)
        return self._rows["rows"], self._rows["rhs"]

    def max_violation(self, p: np.ndarray) -> np.ndarray:
        """Largest half-space violation (nf,) of xy point ``p`` (2,) per foothold."""
        if self.n_footholds == 0:
            return np.zeros(0)
        return np.maximum.reduceat(self.Fs @ p - self.cs, self.row_start[:-1])

    def big_m_rows(self, assignment: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of the unchosen footholds' relaxed constraints for a full assignment.

        For step ``j`` on foothold ``a``: ``F_i p <= c_i + M`` and
        ``|n_i . p - b_i| <= M`` for every ``i != a``, with ``p_z`` on plane
        ``a``. Returns ``(rows (k, nz), lower (k,), upper (k,))``.
        """
        nz, M = self.nz, self.big_m
        rows, lo, hi = [], [], []
        for j, a in enumerate(assignment):
            keep = np.ones(self.Fs.shape[0], dtype=bool)
            keep[self.row_start[a]:self.row_start[a + 1]] = False
            blk = np.zeros((int(keep.sum()), nz))
            blk[:, self.p_cols[j]] = self.Fs[keep]
            rows.append(blk)
            lo.append(np.full(blk.shape[0], -INF))
            hi.append(self.cs[keep] + M)
            others = np.arange(self.n_footholds) != a
            na, ba = self.normal[a], self.offset[a]
            ni, bi = self.normal[others], self.offset[others]
            # n_i . (p_xy, h_a(p_xy)) with h_a = (b_a - n_a,xy . p_xy) / n_a,z
            coef = ni[:, :2] - np.outer(ni[:, 2], na[:2] / na[2])
            const = ni[:, 2] * ba / na[2]
            blk = np.zeros((coef.shape[0], nz))
            blk[:, self.p_cols[j]] = coef
            rows.append(blk)
            lo.append(bi - M - const)
            hi.append(bi + M - const)
        if not rows:
            return np.zeros((0, nz)), np.zeros(0), np.zeros(0)
        return np.vstack(rows), np.concatenate(lo), np.concatenate(hi)

    def step_height(self, j: int, a: int, z: np.ndarray) -> float:
        """Height of step ``j`` on foothold ``a``'s plane at its xy position."""
        p = z[self.p_cols[j]]
        n = self.normal[a]
        return float((self.offset[a] - n[:2] @ p) / n[2])

    def containing_all(self, z: np.ndarray) -> np.ndarray:
        """(nf, S) bool: whether foothold ``i``'s half-spaces contain step ``j``'s xy position."""
        P = z[self.p_cols]  # (S, 2)
        viol = self.Fs @ P.T - self.cs[:, None]
        return np.maximum.reduceat(viol, self.row_start[:-1], axis=0) <= self.primal_tol

    def containing(self, j: int, z: np.ndarray) -> list[int]:
        """Footholds whose half-spaces contain step ``j``'s xy position."""
        viol = self.max_violation(z[self.p_cols[j]])
        return [int(i) for i in np.flatnonzero(viol <= self.primal_tol)]

    def big_m_satisfied(self, assignment: Sequence[int], z: np.ndarray,
                        viol: np.ndarray | None = None) -> bool:
        """Whether ``z`` satisfies every relaxed (big-M) row of ``assignment``.

        The chosen foothold's own rows hold at ``z`` already, so checking all
        rows against ``M`` is the same as checking the unchosen ones. ``viol``: the
        half-space residuals ``Fs @ P' - cs`` (sum m_i, S) when already known.
        """
        if self.n_footholds <= 1 or self.n_steps == 0:
            return True
        M, tol = self.big_m, self.primal_tol
        if self._lists is None:
            self._lists = (self.normal.tolist(), self.offset.tolist(), self.p_cols.tolist())
        normals, offsets, pcols = self._lists
        zl = z.tolist()
        pts = []
        for j, a in enumerate(assignment):
            n = normals[a]
            px, py = zl[pcols[j][0]], zl[pcols[j][1]]
            pts.append((px, py, (offsets[a] - n[0] * px - n[1] * py) / n[2]))
        P3 = np.array(pts)  # (S, 3)
        if viol is None:
            viol = self.Fs @ P3[:, :2].T - self.cs[:, None]
        if float(_max(viol, axis=None)) > M + tol:
            return False
        plane = self.normal @ P3.T
        plane -= self.offset[:, None]
        np.abs(plane, out=plane)
        return float(_max(plane, axis=None)) <= M + tol

    def corners(self) -> tuple[np.ndarray, np.ndarray]:
        """Polygon corners recomputed from the half-spaces (see :func:`corners_from_halfspaces`).

        Uses ``corners_xy`` / ``corners_ok`` when the caller supplied them.

        Returns
        -------
        V : (sum m_i, 2) array
        ok : (nf,) bool array
        """
        if self.corners_xy is not None and self.corners_ok is not None:
            return self.corners_xy, self.corners_ok
        if "corners" not in self._rows:
            if self.corner_source is not None:
                V, ok = self.corner_source()
            else:
                V, ok = corners_from_halfspaces(self.Fs, self.cs, self.row_start)
            self._rows["corners"] = V
            self._rows["corners_ok"] = ok
        return self._rows["corners"], self._rows["corners_ok"]

    def next_row(self) -> np.ndarray:
        """Index of the next row of the same foothold, cyclically (sum m_i,)."""
        if "next_row" not in self._rows:
            self._rows["next_row"] = _next_in_group(self.row_start)
        return self._rows["next_row"]

    def _h_solves(self) -> np.ndarray:
        """``H^-1 [-f, E]`` with ``E`` selecting the footstep columns (cached), (nz, 1 + 2S).

        One LAPACK ``dposv`` (Cholesky, ``H = U' U``), whose factor is kept
        for :meth:`cholesky_inverse`. Measured right after a Gurobi solve (the
        benchmark's cold caches) it costs about 55 us against 115 us for
        ``np.linalg.solve`` (LU), 10 against 22 us warm.
        """
        if "h_solves" not in self._rows:
            rhs = _selector(self.nz, self.p_cols).copy()
            np.negative(self.f, out=rhs[:, 0])
            U, X, info = _dposv(self.H, rhs)
            if info != 0:
                raise ValueError(f"CondensedMIQP: H is not positive definite (dposv info {info})")
            self._rows["h_solves"] = X
            self._rows["chol_raw"] = U
        return self._rows["h_solves"]

    def cholesky_inverse(self) -> np.ndarray:
        """``U^-1`` (nz, nz), upper triangular, with ``H = U' U`` (cached).

        ``z = z_unc + U^-1 w`` turns the objective into ``1/2 w'w`` plus the
        unconstrained minimum (``z_unc = -H^-1 f``): the node QPs are handed to
        DAQP in ``w`` (:class:`_NodeSolver`).
        """
        if "chol_inv" not in self._rows:
            self._h_solves()
            Ui, info = _dtrtri(self._rows["chol_raw"], lower=0)
            if info != 0:
                raise ValueError(f"CondensedMIQP: singular Cholesky factor (dtrtri info {info})")
            # dposv leaves H's strict lower triangle in its factor; dtrtri keeps it.
            Ui *= _upper_mask(self.nz)
            self._rows["chol_inv"] = Ui
        return self._rows["chol_inv"]

    def h_inverse(self) -> np.ndarray:
        """``H^-1 = U^-1 U^-T`` (nz, nz), symmetric (cached)."""
        if "h_inv" not in self._rows:
            Ui = self.cholesky_inverse()
            Hi = Ui @ Ui.T
            Hi += Hi.T
            Hi *= 0.5
            self._rows["h_inv"] = Hi
        return self._rows["h_inv"]

    def unconstrained_minimiser(self) -> np.ndarray:
        """``-H^-1 f``: the minimiser of the objective without any constraint."""
        return self._h_solves()[:, 0].copy()

    def set_bounds_all(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Give :meth:`bounds_all` its arrays (``[lb; bl]``, ``[ub; bu]``) when already built."""
        n = self.nz + self.bl.shape[0]
        if lower.shape != (n,) or upper.shape != (n,):
            raise ValueError(f"set_bounds_all: expected shapes ({n},)")
        self._rows["lower_all"], self._rows["upper_all"] = lower, upper

    def bounds_all(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` of ``[z; G z]`` stacked (nz + mg,) (cached)."""
        if "lower_all" not in self._rows:
            self._rows["lower_all"] = np.concatenate([self.lb, self.bl])
            self._rows["upper_all"] = np.concatenate([self.ub, self.bu])
        return self._rows["lower_all"], self._rows["upper_all"]

    def step_metric(self) -> np.ndarray:
        """``S_j = E_j H^-1 E_j'`` for each future step, shape (S, 2, 2)."""
        X = self._h_solves()[self.p_cols.reshape(-1), 1:]
        out = np.empty((self.n_steps, 2, 2))
        for j in range(self.n_steps):
            out[j] = X[2 * j:2 * j + 2, 2 * j:2 * j + 2]
        return out

    def satisfies_general_rows(self, z: np.ndarray) -> bool:
        """Whether ``z`` meets the simple bounds and the general rows (within ``primal_tol``)."""
        tol = self.primal_tol
        lower, upper = self.bounds_all()
        v = np.concatenate([z, self.G @ z])
        lo = lower - v
        if float(_max(lo)) > tol:
            return False
        np.subtract(v, upper, out=lo)
        return float(_max(lo)) <= tol

    def objective(self, z: np.ndarray) -> float:
        """The paper's cost at ``z``."""
        return float(0.5 * z @ self.H @ z + self.f @ z + self.r)


@dataclass(frozen=True)
class BnBResult:
    """Outcome of :func:`solve_bnb`.

    Attributes
    ----------
    status : {"optimal", "budget", "infeasible"}
        ``"budget"``: the time or QP budget ran out; ``z``/``assignment`` are
        the best incumbent (``None`` when none was found).
    z : (nz,) array or None
    assignment : tuple of int or None
        Foothold index per future step.
    cost : float
        Objective of the incumbent (``inf`` without one).
    lower_bound : float
        Proven lower bound on the optimum (``inf`` if infeasible).
    qp_count : int
        QPs solved.
    node_count : int
        Nodes popped from the queue.
    reason : str
        Why the search ended, for logs and the typed infeasible result.
    """

    status: str
    z: np.ndarray | None
    assignment: tuple[int, ...] | None
    cost: float
    lower_bound: float
    qp_count: int
    node_count: int
    reason: str


class _NodeSolver:
    """One DAQP model holding every row; nodes toggle foothold rows by ``sense`` flags.

    A node QP may be given a *cutoff* (the incumbent's cost): DAQP is a dual
    active-set method whose objective rises monotonically through
    dual-feasible iterates, each a lower bound on the QP's optimum, and its
    ``fval_bound`` setting stops it once that bound passes the cutoff. Such a
    node cannot improve the incumbent and is reported like an infeasible one
    (``(None, inf)``), usually after a fraction of the iterations.
    """

    def __init__(self, prob: CondensedMIQP) -> None:
        self.prob = prob
        nz, n_gen, S = prob.nz, prob.G.shape[0], prob.n_steps
        mt = prob.Fs.shape[0]
        self.n_gen = n_gen
        self.off = off = nz + n_gen
        self.m_total = mt
        # DAQP gets every node QP in whitened coordinates: with H = U'U and z_unc = -H^-1 f,
        # z = z_unc + U^-1 w makes the objective 1/2 w'w + const, so DAQP's set-up takes its
        # diagonal-Hessian path (no Cholesky, no triangular transform of every row: about 35
        # instead of 80 us warm for the ~280 rows at 15 footholds). Every row, the simple
        # bounds on z included, becomes a general row a' U^-1 w in DAQP's order [I; G;
        # foothold rows]: the same LDP DAQP forms internally, so the same iterates, the same
        # multipliers (a row's multiplier does not depend on the coordinates) and the same
        # objective (DAQP's internal one, 1/2 w'w; see ``_offset``).
        z0 = prob.unconstrained_minimiser()
        Ui = prob.cholesky_inverse()
        self._z0, self._Ui = z0, Ui
        m = off + S * mt
        M = np.empty((m, nz))
        M[:nz] = Ui
        np.matmul(prob.G, Ui, out=M[nz:off])
        pc = prob.p_cols.tolist()
        shift = np.empty(m)
        shift[:nz] = z0
        np.matmul(prob.G, z0, out=shift[nz:off])
        np.matmul(z0[prob.p_cols], prob.Fs.T, out=shift[off:].reshape(S, mt))
        upper = np.empty(m)
        lower = np.empty(m)
        upper[:nz], lower[:nz] = prob.ub, prob.lb
        upper[nz:off], lower[nz:off] = prob.bu, prob.bl
        upper[off:].reshape(S, mt)[:] = prob.cs
        lower[off:] = -INF
        for j in range(S):
            c = pc[j][0]
            np.matmul(prob.Fs, Ui[c:c + 2], out=M[off + j * mt:off + (j + 1) * mt])
        # (+-INF minus a shift of a few metres stays +-INF in floating point.)
        upper -= shift
        lower -= shift
        # Foothold rows are switched off by DAQP's IMMUTABLE flag: an inactive immutable
        # row is never added to the working set, so the node QP ignores it (cheaper than
        # changing bounds, which makes DAQP transform every bound again).
        self._off_flags = np.zeros(m, dtype=np.int32)
        self._off_flags[off:] = _DAQP_IMMUTABLE
        self._disabled = self._off_flags != 0
        self._applied: list[int] = [-1] * S
        eye, zero = _identity(nz)
        self.model = daqp.Model()
        self.model.setup(eye, zero, M, upper, lower, self._off_flags.copy())
        self.model.settings = {"primal_tol": prob.primal_tol, "eps_prox": 0.0}
        # DAQP compares its bound with its own objective 1/2 w'w, which exceeds the nominal
        # 1/2 z'Hz + f'z by 1/2 f'H^-1 f (checked in the tests).
        self._offset = float(-0.5 * prob.f @ z0) - prob.r
        self._bound = INF
        self.qp_count = 0
        self._lam: np.ndarray | None = None
        self._rows_full: np.ndarray | None = None
        # Rows of step j on foothold a (DAQP order): off + j mt + rs[a] .. off + j mt + rs[a + 1].
        self._rs = prob.row_start.tolist()

    @property
    def n_rows(self) -> int:
        """Rows in DAQP's order (simple bounds, general rows, foothold rows)."""
        return self._off_flags.shape[0]

    def row_index(self, j: int, a: int, rows: list[int]) -> list[int]:
        """DAQP indices of rows ``rows`` (within the foothold) of step ``j`` on foothold ``a``."""
        base = self.off + j * self.m_total + self._rs[a]
        return [base + r for r in rows]

    @property
    def rows_full(self) -> np.ndarray:
        """Every constraint row in ``z`` and DAQP's order, ``[I; G; foothold rows]``
        (nz + rows, nz) (built on first use)."""
        if self._rows_full is None:
            prob = self.prob
            nz, mt = prob.nz, self.m_total
            full = np.zeros((self.off + prob.n_steps * mt, nz))
            full[:nz] = np.eye(nz)
            full[nz:self.off] = prob.G
            for j, (c, _) in enumerate(prob.p_cols.tolist()):
                full[self.off + j * mt:self.off + (j + 1) * mt, c:c + 2] = prob.Fs
            self._rows_full = full
        return self._rows_full

    @property
    def last_lam(self) -> np.ndarray | None:
        """DAQP multipliers of the last successful solve (signed: < 0 at a lower bound)."""
        return self._lam

    @property
    def last_working_set(self) -> np.ndarray | None:
        """DAQP sense flags of the last successful solve (1 active, +2 at the lower bound)."""
        return None if self._lam is None else _working_set(self._lam)

    def _set_cutoff(self, cutoff: float) -> None:
        bound = cutoff + self._offset if math.isfinite(cutoff) else INF
        if bound != self._bound:
            self._bound = bound
            self.model.settings = {"fval_bound": bound}

    def solve(self, assignment: Sequence[int], warm: np.ndarray | None = None,
              cutoff: float = math.inf) -> tuple[np.ndarray | None, float]:
        """QP of a node; ``assignment[j] < 0`` marks an unassigned step.

        ``warm`` is a DAQP working set (``sense`` flags) to start from, usually
        the parent's (:attr:`last_working_set`); without it DAQP starts from
        the zero working set. ``cutoff``: see the class docstring. Returns
        ``(z, objective)``; ``(None, inf)`` when infeasible or cut off.
        """
        applied = self._applied
        flags, disabled = self._off_flags, self._disabled
        rs, off, mt = self._rs, self.off, self.m_total
        for j, a in enumerate(assignment):
            b = applied[j]
            if a == b:
                continue
            base = off + j * mt
            if b >= 0:
                lo, hi = base + rs[b], base + rs[b + 1]
                flags[lo:hi] = _DAQP_IMMUTABLE
                disabled[lo:hi] = True
            if a >= 0:
                lo, hi = base + rs[a], base + rs[a + 1]
                flags[lo:hi] = 0
                disabled[lo:hi] = False
            applied[j] = a
        self._set_cutoff(cutoff)
        # The warm working set never holds a row this node switches off (a child keeps its
        # parent's rows); np.where guards against a caller's stale set all the same.
        self.model.update(sense=flags if warm is None else np.where(disabled, flags, warm))
        self.qp_count += 1
        w, fval, flag, info = self.model.solve()
        if flag in _DAQP_OK:
            self._lam = info["lam"]
            z = self._Ui @ w
            z += self._z0
            return z, float(fval) - self._offset
        if flag != _DAQP_INFEASIBLE:
            log.warning("DAQP exit flag %d on a node QP; treating the node as infeasible", flag)
        return None, float("inf")

    def solve_exact_leaf(self, assignment: Sequence[int], warm: np.ndarray | None = None,
                         cutoff: float = math.inf,
                         ) -> tuple[np.ndarray | None, float]:
        """Leaf QP, exact: re-solved with every big-M row when the first solve violates one."""
        z, cost = self.solve(assignment, warm, cutoff)
        if z is None or self.prob.big_m_satisfied(assignment, z):
            return z, cost
        log.debug("leaf %s violates a big-M row; solving again with all of them", assignment)
        z, cost = solve_assignment(self.prob, assignment, count=self)
        if cost >= cutoff:
            return None, float("inf")
        return z, cost


def solve_assignment(
    prob: CondensedMIQP, assignment: Sequence[int], count: _NodeSolver | None = None
) -> tuple[np.ndarray | None, float]:
    """Solve the QP of one full assignment with every row (brute-force building block).

    Parameters
    ----------
    prob : CondensedMIQP
    assignment : sequence of int
        Foothold index per future step.

    Returns
    -------
    z : (nz,) array or None
        ``None`` when this assignment is infeasible.
    cost : float
        The paper's cost (``inf`` when infeasible).
    """
    rows, rhs = prob.foothold_row_blocks()
    mt = prob.Fs.shape[0]
    sel: list[int] = []
    for j, a in enumerate(assignment):
        if not 0 <= a < prob.n_footholds:
            raise ValueError(f"assignment[{j}] = {a} is not a foothold index")
        sel.extend(range(j * mt + int(prob.row_start[a]), j * mt + int(prob.row_start[a + 1])))
    mrows, mlo, mhi = prob.big_m_rows(assignment)
    A = np.vstack([prob.G, rows[sel], mrows])
    upper = np.concatenate([prob.ub, prob.bu, rhs[sel], mhi])
    lower = np.concatenate([prob.lb, prob.bl, np.full(len(sel), -INF), mlo])
    if count is not None:
        count.qp_count += 1
    x, fval, flag, _ = daqp.solve(
        prob.H, prob.f, A, upper, lower, primal_tol=prob.primal_tol, eps_prox=0.0
    )
    if flag in _DAQP_OK:
        return np.array(x, dtype=float), float(fval) + prob.r
    return None, float("inf")


class _Geometry:
    """Per-solve data for the child bounds (:meth:`deltas`).

    The half-space bound of a foothold for a step ``j`` now at ``p`` is
    ``max_r 1/2 max(0, a_r' p - c_r)^2 / (a_r' S_j a_r)`` over its rows
    ``r``: the minimum of the quadratic lower model ``1/2 (q - p)' S_j^-1 (q
    - p)`` over the half-space of row ``r`` alone, so a valid lower bound on
    its minimum over the polygon. (The exact projection onto the polygon is
    tighter near corners; measured on the benchmark instances it saved under
    3 % of the QPs and cost more than it saved.) :meth:`_dual_rows` adds the
    parent's active rows to it.
    """

    def __init__(self, prob: CondensedMIQP, S_metric: np.ndarray) -> None:
        self.prob = prob
        self.starts = prob.row_start[:-1]
        F = prob.Fs
        # a' S_j a of every stacked row for every step (S_j symmetric 2x2).
        quad = np.empty((3, F.shape[0]))
        f0, f1 = F[:, 0], F[:, 1]
        np.multiply(f0, f0, out=quad[0])
        np.multiply(f0, f1, out=quad[1])
        quad[1] *= 2.0
        np.multiply(f1, f1, out=quad[2])
        coef = S_metric.reshape(-1, 4)[:, [0, 1, 3]]
        self.quad = quad
        q_free = coef @ quad  # (S, rows): a' S_j a
        self.inv_curv = 0.5 / q_free
        # Floor of the dual bounds' curvature (a rounding guard; a larger q only weakens).
        self.q_floor = 1e-6 * q_free
        self.S_list = coef.tolist()
        self._per_free: dict[tuple[int, ...], tuple] = {}

    def deltas(self, free: list[int], z: np.ndarray, lam: np.ndarray | None = None,
               rows: np.ndarray | None = None) -> np.ndarray:
        """Lower bounds (len(free), nf) on the cost increase of each free step in each foothold.

        ``z`` is the parent's QP solution. Without ``lam`` these are the
        half-space bounds of the class docstring; with the parent's DAQP
        multipliers ``lam`` (signed, in the order of ``rows``, the parent's
        constraint rows ``[I; A]``) each row's bound is also the dual bound
        of :meth:`_dual_rows`, and the larger is kept.
        """
        prob = self.prob
        key = tuple(free)
        per = self._per_free.get(key)
        if per is None:
            cols = prob.p_cols[free]
            per = (cols, cols.reshape(-1), self.inv_curv[free], self.q_floor[free],
                   [self.S_list[j] for j in free])
            self._per_free[key] = per
        v = z[per[0]] @ prob.Fs.T  # (nfree, R): a' p_j - c per row
        v -= prob.cs
        np.maximum(v, 0.0, out=v)
        out = v * v
        out *= per[2]
        if lam is not None and rows is not None:
            act = np.flatnonzero(lam)
            if act.size:
                dual = self._dual_rows(per, v, lam[act], rows[act])
                if dual is not None:
                    np.maximum(out, dual, out=out)
        out = np.maximum.reduceat(out, self.starts, axis=1)
        # Guard the bound against the QP's own tolerance.
        out *= 1.0 - 1e-7
        out -= 1e-12
        return out

    def _dual_rows(self, per: tuple, v: np.ndarray, lam: np.ndarray,
                   Aw: np.ndarray) -> np.ndarray | None:
        """Per-row dual bounds (nfree, R) from the parent's active rows, or None.

        The parent QP ``min 1/2 z'Hz + f'z`` has the active rows ``Aw z = bw``
        with multipliers ``lam`` (DAQP's signs: ``> 0`` at an upper bound,
        ``< 0`` at a lower one). Dropping the inactive rows and adding a
        foothold row ``a' p_j <= c`` relaxes the child, so any dual-feasible
        point of that small problem bounds it. Along ``y = lam + t Y a``, with
        ``Y = -(Aw H^-1 Aw')^-1 Aw H^-1 E_j'`` the least-norm multiplier
        change (the active rows held as equalities), the dual value is
        exactly ``parent + t v - t^2 q / 2`` with ``v = a' p_j* - c`` and ``q
        = || Aw' Y a + E_j' a ||^2_{H^-1}`` (the parent's stationarity and
        complementarity cancel the rest). The multipliers keep their signs
        while ``1 + t (Y a)_k / lam_k >= 0``, i.e. for ``t <= 1/g`` with ``g =
        max_k (-(Y a)_k / lam_k)``; the best such ``t``, ``v / max(q, v g)``,
        gives the bound. With ``Y = 0`` it is the half-space bound; where the
        parent leans on the CoM box (the slack active), ``q`` is far below
        ``a' S_j a`` and the bound far tighter.
        """
        prob = self.prob
        HA = Aw @ prob.h_inverse()  # (k, nz)
        Mw = HA @ Aw.T
        B = HA[:, per[1]]  # (k, 2 nfree)
        _, Y, info = _dposv(Mw, B)
        if info != 0:
            return None
        np.negative(Y, out=Y)
        # q's 2x2 forms, exact for the Y computed: S_j + B'Y + Y'(Mw Y + B).
        P = Mw @ Y
        P += B
        Cl = (B.T @ Y + Y.T @ P).tolist()
        coef = []
        for f, Sj in enumerate(per[4]):
            a, b = 2 * f, 2 * f + 1
            coef.append([Sj[0] + Cl[a][a], Sj[1] + 0.5 * (Cl[a][b] + Cl[b][a]),
                         Sj[2] + Cl[b][b]])
        q = np.array(coef) @ self.quad  # (nfree, R)
        np.maximum(q, per[3], out=q)
        Y /= lam[:, None]
        # g: min_k (Y a)_k / lam_k per free step and row (negated below).
        g = np.matmul(prob.Fs, Y.T.reshape(v.shape[0], 2, -1)).min(axis=2)
        g *= v
        np.negative(g, out=g)
        t = np.maximum(q, g, out=g)
        np.divide(v, t, out=t)
        q *= t
        q *= -0.5
        q += v
        q *= t
        return q


def _child_by_projection(
    prob: CondensedMIQP, j: int, a: int, z_unc: np.ndarray, root_cost: float,
) -> tuple[np.ndarray, float, list[int], list[float]] | None:
    """QP of "step ``j`` on foothold ``a``" below an unconstrained root, or None.

    Without the general rows, the child minimises ``1/2 z'Hz + f'z`` with
    step ``j``'s xy ``p`` in polygon ``a``; over the other variables that is
    ``root_cost + 1/2 (p - p*)' S_j^-1 (p - p*)`` (``p* = z_unc[p_cols[j]]``,
    ``S_j = E_j H^-1 E_j'``) at ``z = z_unc + H^-1 E_j' S_j^-1 (p - p*)``.
    This 2D problem is solved by its KKT conditions, which are sufficient
    (convex): ``p*`` when it lies in the polygon; else the projection onto a
    violated row's line (multiplier ``(a' p* - c) / (a' S_j a) > 0``) that
    meets the other rows; else an intersection of two rows that meets every
    row with both multipliers ``>= 0``. When none qualifies within the
    tolerances, or ``z`` violates a simple bound or general row, None is
    returned (the caller asks DAQP); otherwise ``z`` is the child QP's unique
    minimiser. Plain floats: a polygon has a handful of rows.

    Returns ``(z, cost, rows, multipliers)``: the polygon's active rows
    (indices within the foothold) and their multipliers, which are the child
    QP's (stationarity ``H z + f + E_j' sum_r mu_r a_r = 0`` with the general
    rows inactive): ``S_j^-1 (p - p*) = -sum_r mu_r a_r``.
    """
    lo, hi = prob._row_start_list[a], prob._row_start_list[a + 1]
    Fl, cl = prob.foothold_lists()
    F, c = Fl[lo:hi], cl[lo:hi]
    X = prob._h_solves()
    c0 = int(prob.p_cols[j, 0])
    Xj = X[:, 1 + 2 * j:3 + 2 * j]  # H^-1 E_j'  (nz, 2)
    (s00, s01), (_, s11) = Xj[c0:c0 + 2].tolist()  # S_j = E_j H^-1 E_j'
    px, py = z_unc[c0:c0 + 2].tolist()
    tol = prob.primal_tol
    m = hi - lo
    r = [f0 * px + f1 * py - ck for (f0, f1), ck in zip(F, c, strict=True)]
    rows: list[int]
    mus: list[float]
    found = False
    if max(r) <= tol:
        w0 = w1 = 0.0
        rows, mus, found = [], [], True
    if not found:
        for k in range(m):
            if r[k] <= 0.0:
                continue
            f0, f1 = F[k]
            sa0, sa1 = s00 * f0 + s01 * f1, s01 * f0 + s11 * f1
            t = r[k] / (f0 * sa0 + f1 * sa1)
            qx, qy = px - t * sa0, py - t * sa1
            if all(g0 * qx + g1 * qy - cg <= tol for (g0, g1), cg in zip(F, c, strict=True)):
                w0, w1 = -t * f0, -t * f1  # S_j^-1 (q - p*)
                rows, mus, found = [k], [t], True
                break
    if not found:
        det_s = s00 * s11 - s01 * s01
        for i in range(m):
            ai0, ai1 = F[i]
            for k in range(i + 1, m):
                ak0, ak1 = F[k]
                det = ai0 * ak1 - ai1 * ak0
                if abs(det) <= 1e-12:
                    continue
                qx = (ak1 * c[i] - ai1 * c[k]) / det
                qy = (ai0 * c[k] - ak0 * c[i]) / det
                if not all(g0 * qx + g1 * qy - cg <= tol
                           for (g0, g1), cg in zip(F, c, strict=True)):
                    continue
                dx, dy = qx - px, qy - py
                w0, w1 = (s11 * dx - s01 * dy) / det_s, (s00 * dy - s01 * dx) / det_s
                mu_i = -(ak1 * w0 - ak0 * w1) / det
                mu_k = -(ai0 * w1 - ai1 * w0) / det
                if mu_i < 0.0 or mu_k < 0.0:
                    continue
                rows, mus, found = [i, k], [mu_i, mu_k], True
                break
            if found:
                break
    if not found:
        return None
    z = Xj @ np.array((w0, w1))
    z += z_unc
    if not prob.satisfies_general_rows(z):
        return None
    # S_j^-1 (q - p*) = w, so the cost increase is (q - p*)' w / 2 = w' S_j w / 2.
    inc = 0.5 * (w0 * (s00 * w0 + s01 * w1) + w1 * (s01 * w0 + s11 * w1))
    keep = [(rr, mu) for rr, mu in zip(rows, mus, strict=True) if mu > 0.0]
    return z, root_cost + inc, [rr for rr, _ in keep], [mu for _, mu in keep]


def _working_set(lam: np.ndarray) -> np.ndarray:
    """DAQP sense flags of multipliers ``lam`` (1 active at the upper bound, 3 at the lower)."""
    out = (lam != 0.0).astype(np.int32)
    out[lam < 0.0] = 3
    return out


def solve_bnb(
    prob: CondensedMIQP,
    *,
    first_guess: Sequence[int] | None = None,
    rel_tol: float = 1e-9,
    max_qps: int | None = None,
    out_of_time: Callable[[], bool] | None = None,
) -> BnBResult:
    """Exact best-first branch-and-bound (see the module docstring).

    Parameters
    ----------
    prob : CondensedMIQP
    first_guess : sequence of int, optional
        An assignment (usually the previous solve's) tried as the first
        incumbent when the root relaxation is not already feasible and the
        first node of the search does not give one.
    rel_tol : float
        Nodes whose bound is within ``rel_tol * max(1, |incumbent|)`` of the
        incumbent are pruned.
    max_qps : int, optional
        QP budget; when reached the best incumbent is returned with status
        ``"budget"``.
    out_of_time : callable, optional
        Called before each node; returning True ends the search like
        ``max_qps``. (The caller owns the clock.)

    Returns
    -------
    BnBResult
    """
    S, nf = prob.n_steps, prob.n_footholds
    if nf == 0:
        return BnBResult("infeasible", None, None, float("inf"), float("inf"), 0, 0,
                         "no footholds to step on")
    made: list[_NodeSolver] = []
    extra_qps = 0  # QPs solved without DAQP (the unconstrained root)

    def node_solver() -> _NodeSolver:
        if not made:
            made.append(_NodeSolver(prob))
        return made[0]

    def qp_count() -> int:
        return extra_qps + (made[0].qp_count if made else 0)

    best_z: np.ndarray | None = None
    best_a: tuple[int, ...] | None = None
    best = float("inf")
    nodes = 0

    def cutoff() -> float:
        """Bounds at or above this cannot improve the incumbent (inf without one)."""
        if not math.isfinite(best):
            return math.inf
        return best - rel_tol * max(1.0, abs(best))

    def result(status: str, lower: float, reason: str) -> BnBResult:
        return BnBResult(status, best_z, best_a, best, lower, qp_count(), nodes, reason)

    starts = prob.row_start[:-1]

    def completion(assign: tuple[int, ...], z: np.ndarray) -> tuple[int, ...] | None:
        """A full assignment that ``z`` satisfies, or None."""
        viol = prob.Fs @ z[prob.p_cols].T  # (sum m_i, S)
        viol -= prob.cs[:, None]
        inside = (np.maximum.reduceat(viol, starts, axis=0) <= prob.primal_tol).T.tolist()
        choices = []
        for j, a in enumerate(assign):
            if a >= 0:
                choices.append([a])
            else:
                opts = [i for i, ok in enumerate(inside[j]) if ok]
                if not opts:
                    return None
                choices.append(opts)
        # Usually one choice each; try combinations in order, bounded by overlap count.
        stack: list[tuple[int, ...]] = [()]
        for opts in choices:
            stack = [s + (o,) for s in stack for o in opts][:64]
        for full in stack:
            if prob.big_m_satisfied(full, z, viol=viol):
                return full
        return None

    has_budget = max_qps is not None or out_of_time is not None

    def budget_hit() -> bool:
        if max_qps is not None and qp_count() >= max_qps:
            return True
        return out_of_time is not None and out_of_time()

    unassigned = tuple([-1] * S)
    # Leaves already solved exactly (the warm-start guess); never solved twice.
    solved_leaves: set[tuple[int, ...]] = set()
    if S == 0:
        z, cost = node_solver().solve(())
        if z is None:
            return result("infeasible", float("inf"), "the QP without footsteps is infeasible")
        best_z, best_a, best = z, (), cost
        return result("optimal", cost, "no future footsteps")

    if nf == 1:
        # One foothold: a single assignment, and its QP is the whole problem.
        only = tuple([0] * S)
        z, cost = node_solver().solve_exact_leaf(only)
        nodes = 1
        if z is None:
            return result("infeasible", float("inf"),
                          "no foothold assignment is feasible (the only foothold cannot host "
                          "every step under the no-crossing, CoM-box, ankle and end-of-swing "
                          "constraints)")
        best_z, best_a, best = z, only, cost
        return result("optimal", cost, "single assignment")

    # The root QP's unconstrained minimiser solves it whenever it is feasible (common on
    # easy terrain): one Cholesky solve, and no DAQP set-up at all if it also closes.
    z_unc = prob.unconstrained_minimiser()
    z_root: np.ndarray | None
    root_unconstrained = prob.satisfies_general_rows(z_unc)
    if root_unconstrained:
        extra_qps += 1
        # At -H^-1 f the objective is r + f' z / 2.
        z_root, root_cost = z_unc, prob.r + 0.5 * float(prob.f @ z_unc)
    else:
        z_root, root_cost = node_solver().solve(unassigned)
    if z_root is None:
        return result("infeasible", float("inf"),
                      "relaxation infeasible: the CoM box, ankle-torque, no-crossing and "
                      "end-of-swing constraints conflict before any foothold is imposed")
    full = completion(unassigned, z_root)
    if full is not None:
        best_z, best_a, best = z_root, full, root_cost
        return result("optimal", root_cost, "root relaxation feasible")

    # The guess is solved once the search has processed one node without an incumbent:
    # the root's best child usually closes the search by itself (then the guess would be
    # one QP more), otherwise the guess is the first incumbent and prunes the rest.
    guess: tuple[int, ...] | None = None
    if first_guess is not None and len(first_guess) == S and all(
        0 <= a < nf for a in first_guess
    ):
        guess = tuple(int(a) for a in first_guess)

    geo_cache: list[_Geometry] = []

    def geometry() -> _Geometry:
        if not geo_cache:
            geo_cache.append(_Geometry(prob, prob.step_metric()))
        return geo_cache[0]

    counter = 0
    # Heap entries are sibling groups: (key of the group's next child, counter, parent
    # assignment, branching step, children as (key, foothold) sorted by key, position of
    # the next child, parent's DAQP working set, inherited bounds). A group is pushed
    # back with its next child's key when one is popped, so children that the incumbent
    # prunes are never materialised.
    Group = tuple[float, int, tuple[int, ...], int, list[tuple[float, int]], int,
                  "np.ndarray | None", "np.ndarray | None"]
    heap: list[Group] = []

    def branch(assign: tuple[int, ...], z: np.ndarray, cost: float,
               inherited: np.ndarray | None, lam: np.ndarray | None,
               warm: np.ndarray | None) -> None:
        # Children start DAQP from this node's working set ``warm`` (it stays valid: a child
        # only adds rows).
        nonlocal counter
        limit = cutoff()
        free = [j for j in range(S) if assign[j] < 0]
        geo = geometry()
        # Lower bounds for "step j on foothold i" anywhere below this node: this node's
        # bound plus its delta, or an ancestor's when that is larger (all stay valid).
        bounds = np.empty((S, nf)) if inherited is None else inherited.copy()
        far = -math.inf
        j = free[0]
        dl = geo.deltas(free, z, lam, None if lam is None else node_solver().rows_full)
        dl += cost
        for fi, jj in enumerate(free):
            b = dl[fi]
            if inherited is None:
                bounds[jj] = b
            else:
                np.maximum(bounds[jj], b, out=bounds[jj])
            # Branch on the step that is farthest (in cost) from every foothold.
            m = float(_min(bounds[jj]))
            if m > far:
                far, j = m, jj
        keys = bounds[j].tolist()
        # A child that no foothold point can host (no crossing, end-of-swing box) is
        # rejected by DAQP with one QP when popped (cheaper than a geometric filter here).
        children = sorted((k, i) for i, k in enumerate(keys) if k < limit)
        if children:
            counter += 1
            heapq.heappush(heap, (children[0][0], counter, assign, j, children, 0, warm,
                                  bounds))

    # The root's children get the half-space keys only: on the benchmark instances the
    # dual bounds at the root pruned no QP (they pay off below the root).
    branch(unassigned, z_root, root_cost, None, None,
           made[0].last_working_set if made else None)
    limit = cutoff()
    while heap:
        entry = heapq.heappop(heap)
        key, _, parent, j, children, pos, warm, inherited = entry
        if key >= limit:
            heap.clear()
            break
        if guess is not None and nodes >= 1 and best_z is None and not (
                has_budget and budget_hit()):
            z, cost = node_solver().solve_exact_leaf(guess)
            solved_leaves.add(guess)
            if z is not None:
                best_z, best_a, best = z, guess, cost
                limit = cutoff()
            guess = None
            if key >= limit:
                heap.clear()
                break
        if has_budget and budget_hit():
            heapq.heappush(heap, entry)
            lower = min(heap[0][0], best)
            if best_z is None:
                return result("budget", lower, "budget exhausted before a feasible assignment")
            return result("budget", lower, "budget exhausted; returning the best incumbent")
        if pos + 1 < len(children):
            counter += 1
            heapq.heappush(heap, (children[pos + 1][0], counter, parent, j, children, pos + 1,
                                  warm, inherited))
        assign = parent[:j] + (children[pos][1],) + parent[j + 1:]
        nodes += 1
        is_leaf = -1 not in assign
        if is_leaf and assign in solved_leaves:
            continue
        if root_unconstrained and not is_leaf and parent == unassigned:
            # A child of the unconstrained root: its QP is the root's minimiser moved by one
            # step's projection onto the foothold (no DAQP model needed) whenever that point
            # also meets the general rows; it is kept when it closes or is pruned.
            proj = _child_by_projection(prob, j, children[pos][1], z_root, root_cost)
            if proj is not None:
                z, cost, act_rows, act_lam = proj
                extra_qps += 1
                if cost >= limit:
                    continue
                full = completion(assign, z)
                if full is not None:
                    best_z, best_a, best = z, tuple(full), cost
                    limit = cutoff()
                    continue
                # It branches: its multipliers (in DAQP's row order) are the projection's.
                ns = node_solver()
                lam_p = np.zeros(ns.n_rows)
                lam_p[ns.row_index(j, children[pos][1], act_rows)] = act_lam
                branch(assign, z, max(cost, key), inherited, lam_p, _working_set(lam_p))
                continue
        if is_leaf:
            z, cost = node_solver().solve_exact_leaf(assign, warm, cutoff=limit)
        else:
            z, cost = node_solver().solve(assign, warm, limit)
        lam = node_solver().last_lam
        if z is None or cost >= limit:
            continue
        full = assign if is_leaf else completion(assign, z)
        if full is not None:
            best_z, best_a, best = z, tuple(full), cost
            limit = cutoff()
            continue
        branch(assign, z, max(cost, key), inherited, lam, node_solver().last_working_set)

    if best_z is None:
        return result("infeasible", float("inf"),
                      "no foothold assignment is feasible (every branch infeasible under the "
                      "reach, no-crossing, CoM-box, ankle and end-of-swing constraints)")
    return result("optimal", best, "search complete")
