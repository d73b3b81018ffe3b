"""Verification backends for the MPFC MIQP: Gurobi, cvxpy (SCIP) and brute force.

All three solve exactly the :class:`~controller_client.mpfc.MPFCProblem` that
the project's branch-and-bound solves, but in the paper's *uncondensed* form
(eq. ``mpfc``): ALIP states at every knot, ankle torques, 3D footsteps, one
binary per foothold per future step with big-M constraints (eq. ``bigM``) on
the half-spaces and both sides of the plane equality, and the CoM-box slack.
Solving the uncondensed form checks the condensing as well as the search.

* :class:`GurobiMPFC` builds one ``gurobipy`` model and reuses it: variables
  and the quadratic cost are created once; each solve updates the initial
  state bounds, mode 1's dynamics, the linear cost terms and the foothold
  rows. Gurobi is optional (``bench`` extra) and its pip licence is
  size-limited (about 200 variables with quadratic terms): ``N = 3``,
  ``K = 10`` with up to 15 footholds fits (184 variables).
* :func:`solve_cvxpy` builds the same model in cvxpy for any installed
  mixed-integer QP solver (SCIP by default).
* :func:`solve_brute_force` enumerates every assignment and solves each QP
  with all rows (DAQP); exponential, for tests.
* :func:`random_instance` draws seeded MPFC queries on random stepping
  stones and stairs (shared by the tests and ``footholds bench mpfc``).

None of these is needed at run time.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller_client.mpfc import MPFC, MPFCProblem, condense, rot_z
from controller_client.mpfc_bnb import solve_assignment
from foothold_api.messages import ConvexFoothold

__all__ = [
    "BackendResult",
    "GurobiMPFC",
    "gurobi_available",
    "cvxpy_solver_available",
    "solve_cvxpy",
    "solve_brute_force",
    "Instance",
    "random_instance",
    "random_terrain",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BackendResult:
    """Result of a verification backend.

    Attributes
    ----------
    feasible : bool
    cost : float
        The paper's objective (``inf`` when infeasible).
    footsteps : (N-1, 3) array or None
        Stance-frame footsteps.
    assignment : tuple of int or None
        Chosen foothold index (into ``problem.footholds``) per step.
    solve_time_s : float
        Solver time only (model updates excluded), wall clock.
    cpu_time_s : float
        CPU time of this process during the solver call (all its threads).
        Backend-specific status text.
    """

    feasible: bool
    cost: float
    footsteps: np.ndarray | None
    assignment: tuple[int, ...] | None
    solve_time_s: float
    status: str
    cpu_time_s: float = float("nan")


def gurobi_available() -> bool:
    """Whether gurobipy imports and a licence lets it build a tiny model."""
    try:
        import gurobipy as gp

        env = gp.Env(empty=True)
        env.setParam("OutputFlag", 0)
        env.start()
        env.dispose()
    except Exception:  # noqa: BLE001 - any import or licence failure means "absent"
        return False
    return True


def cvxpy_solver_available(name: str) -> bool:
    """Whether cvxpy lists ``name`` (e.g. ``"SCIP"``) as installed."""
    try:
        import cvxpy as cp
    except ImportError:
        return False
    return name in cp.installed_solvers()


def _disturbance_terms(prob: MPFCProblem) -> tuple[np.ndarray, np.ndarray]:
    """The disturbance's constant terms ``Ed`` (N, 4) per knot interval and ``r_d`` (4,) per reset.

    Zeros when ``prob`` has no disturbance (the uncondensed dynamics rows then
    equal the paper's).
    """
    if prob.Ed is None or prob.r_d is None:
        return np.zeros((prob.N, 4)), np.zeros(4)
    return prob.Ed, prob.r_d


def _weights(prob: MPFCProblem) -> np.ndarray:
    W = np.zeros((prob.N, prob.K, 4, 4))
    for n in range(prob.N):
        for k in range(prob.K):
            W[n, k] = prob.knot_weight(n, k)
    return W


class GurobiMPFC:
    """Gurobi on the uncondensed MIQP, one model reused across solves.

    Parameters
    ----------
    max_footholds : int
        Binaries allocated per future step (unused ones are fixed to 0).
    n_modes, n_knots : int
        Horizon shape; every problem solved must match.
    threads : int
        Gurobi threads (1 for the benchmark).
    mip_gap : float
        Relative MIP gap (Gurobi's default 1e-4 is too loose to compare
        costs at 1e-5; 1e-9 here).
    presolve : int
        Gurobi ``Presolve`` (the authors turned it off: 0).
    """

    def __init__(self, max_footholds: int, n_modes: int, n_knots: int, *, threads: int = 1,
                 mip_gap: float = 1e-9, presolve: int = 0) -> None:
        import gurobipy as gp
        from gurobipy import GRB

        self._gp, self._GRB = gp, GRB
        self.N, self.K, self.F = n_modes, n_knots, max_footholds
        S = n_modes - 1
        self.env = gp.Env(empty=True)
        self.env.setParam("OutputFlag", 0)
        self.env.start()
        m = gp.Model("mpfc", env=self.env)
        m.Params.Threads = threads
        m.Params.MIPGap = mip_gap
        m.Params.MIPGapAbs = 1e-10
        m.Params.Presolve = presolve
        m.Params.IntFeasTol = 1e-9
        m.Params.FeasibilityTol = 1e-9
        m.Params.OptimalityTol = 1e-9
        self.x = m.addMVar((n_modes, n_knots, 4), lb=-GRB.INFINITY, name="x")
        self.u = m.addMVar((n_modes, n_knots - 1), lb=-GRB.INFINITY, name="u")
        self.p = m.addMVar((max(S, 1), 3), lb=-GRB.INFINITY, name="p")
        self.mu = m.addMVar((max(S, 1), max_footholds), vtype=GRB.BINARY, name="mu")
        self.s = m.addMVar(1, lb=0.0, name="slack")
        self.model = m
        self._per_solve: list[Any] = []
        self._static_key: tuple[object, ...] | None = None

    def close(self) -> None:
        """Free the Gurobi model and environment."""
        self.model.dispose()
        self.env.dispose()

    def _build_static(self, prob: MPFCProblem) -> None:
        """(Re)build the rows that depend only on the parameters."""
        par = prob.params
        key = (id(par), prob.A_r.tobytes(), prob.Ad[1].tobytes() if prob.N > 1 else b"",
               b"" if prob.Ed is None else prob.Ed[1:].tobytes(),
               b"" if prob.r_d is None else prob.r_d.tobytes())
        if key == self._static_key:
            return
        m, x, u, p, s = self.model, self.x, self.u, self.p, self.s
        for c in getattr(self, "_static", []):
            m.remove(c)
        st = []
        N, K = self.N, self.K
        Ed, r_d = _disturbance_terms(prob)
        for n in range(1, N):
            for k in range(K - 1):
                st.append(m.addConstr(
                    x[n, k + 1] == prob.Ad[n] @ x[n, k] + prob.Bd[n] * u[n, k] + Ed[n]))
        for n in range(N - 1):
            step = p[n, :2] - (p[n - 1, :2] if n > 0 else 0.0)
            st.append(m.addConstr(x[n + 1, 0] == prob.A_r @ x[n, K - 1] + prob.B_r @ step + r_d))
        lim = par.ankle_torque_limit_nm
        u.setAttr("LB", -lim)
        u.setAttr("UB", lim)
        for n in range(N):
            for k in range(K):
                if n == 0 and k == 0:
                    continue
                for dim, bound in ((0, par.com_x_limit_m), (1, par.com_y_limit_m)):
                    st.append(m.addConstr(x[n, k, dim] - s[0] <= bound))
                    st.append(m.addConstr(-x[n, k, dim] - s[0] <= bound))
        if not prob.has_slack:
            s.setAttr("UB", 0.0)
        self._static = st
        self._static_key = key

    def solve(self, prob: MPFCProblem) -> BackendResult:
        """Solve ``prob`` (its shape must match the model's)."""
        gp, GRB = self._gp, self._GRB
        if prob.N != self.N or prob.K != self.K:
            raise ValueError("problem horizon does not match the Gurobi model")
        nf = len(prob.footholds)
        if nf > self.F:
            raise ValueError(f"{nf} footholds exceed the model's {self.F}")
        par = prob.params
        self._build_static(prob)
        m, x, u, p, mu, s = self.model, self.x, self.u, self.p, self.mu, self.s
        for c in self._per_solve:
            m.remove(c)
        cons: list[Any] = []
        x.setAttr("LB", -GRB.INFINITY)
        x.setAttr("UB", GRB.INFINITY)
        x[0, 0].setAttr("LB", prob.x0)
        x[0, 0].setAttr("UB", prob.x0)
        K, S = self.K, prob.n_steps
        Ed, _ = _disturbance_terms(prob)
        for k in range(K - 1):
            cons.append(m.addConstr(
                x[0, k + 1] == prob.Ad[0] @ x[0, k] + prob.Bd[0] * u[0, k] + Ed[0]))
        p.setAttr("LB", -GRB.INFINITY)
        p.setAttr("UB", GRB.INFINITY)
        if S and prob.eos_center is not None:
            p[0, :2].setAttr("LB", prob.eos_center - par.end_of_swing_box_m)
            p[0, :2].setAttr("UB", prob.eos_center + par.end_of_swing_box_m)
        mu.setAttr("UB", 0.0)
        M = par.big_m
        for j in range(S):
            if nf:
                mu[j, :nf].setAttr("UB", 1.0)
                cons.append(m.addConstr(mu[j, :nf].sum() == 1))
            else:
                cons.append(m.addConstr(mu[j, 0] == 1))
            for i, fh in enumerate(prob.footholds):
                slackm = M * (1 - mu[j, i])
                for r in range(fh.F.shape[0]):
                    cons.append(m.addConstr(fh.F[r] @ p[j, :2] <= fh.c[r] + slackm))
                cons.append(m.addConstr(fh.normal @ p[j] <= fh.offset + slackm))
                cons.append(m.addConstr(-(fh.normal @ p[j]) <= -fh.offset + slackm))
            dy = p[j, 1] - (p[j - 1, 1] if j > 0 else 0.0)
            if prob.sides[j] == "left":
                cons.append(m.addConstr(dy <= -par.no_crossing_margin_m))
            else:
                cons.append(m.addConstr(dy >= par.no_crossing_margin_m))
            if par.max_step_length_m is not None:
                dx = p[j, 0] - (p[j - 1, 0] if j > 0 else 0.0)
                cons.append(m.addConstr(dx <= par.max_step_length_m))
                cons.append(m.addConstr(dx >= -par.max_step_length_m))
        W = _weights(prob)
        obj = gp.QuadExpr()
        for n in range(prob.N):
            for k in range(K):
                if not np.any(W[n, k]):
                    continue
                e = x[n, k] - prob.x_ref[n, k]
                obj += e @ W[n, k] @ e
        obj += par.r_weight * (u.reshape(-1) @ u.reshape(-1))
        if prob.has_slack:
            obj += par.com_box_slack_weight * (s @ s)
        m.setObjective(obj, GRB.MINIMIZE)
        self._per_solve = cons
        m.update()
        t0, c0 = time.perf_counter(), time.process_time()
        m.optimize()
        elapsed = time.perf_counter() - t0
        cpu = time.process_time() - c0
        status = m.Status
        if status == GRB.OPTIMAL or (status in (GRB.TIME_LIMIT, GRB.SUBOPTIMAL) and m.SolCount):
            steps = np.array(p.X)[:S].copy()
            assign = tuple(int(np.argmax(np.array(mu.X)[j, :nf])) for j in range(S))
            return BackendResult(True, float(m.ObjVal), steps, assign, elapsed,
                                 f"gurobi status {status}", cpu)
        return BackendResult(False, float("inf"), None, None, elapsed, f"gurobi status {status}",
                             cpu)


def solve_cvxpy(prob: MPFCProblem, solver: str = "SCIP", **solver_opts: object) -> BackendResult:
    """Solve ``prob`` with cvxpy and a mixed-integer QP solver (SCIP by default).

    The model is rebuilt for every call (the benchmark runs it on fewer
    instances for that reason).
    """
    import cvxpy as cp

    par = prob.params
    N, K, S, nf = prob.N, prob.K, prob.n_steps, len(prob.footholds)
    x = [cp.Variable((K, 4)) for _ in range(N)]
    u = cp.Variable((N, K - 1))
    p = cp.Variable((max(S, 1), 3))
    mu = cp.Variable((max(S, 1), max(nf, 1)), boolean=True)
    s = cp.Variable(nonneg=True)
    cons = [x[0][0] == prob.x0, cp.abs(u) <= par.ankle_torque_limit_nm]
    Ed, r_d = _disturbance_terms(prob)
    for n in range(N):
        for k in range(K - 1):
            cons.append(x[n][k + 1] == prob.Ad[n] @ x[n][k] + prob.Bd[n] * u[n, k] + Ed[n])
        if n < N - 1:
            step = p[n, :2] - (p[n - 1, :2] if n > 0 else 0.0)
            cons.append(x[n + 1][0] == prob.A_r @ x[n][K - 1] + prob.B_r @ step + r_d)
        lo = 1 if n == 0 else 0
        cons.append(cp.abs(x[n][lo:, 0]) <= par.com_x_limit_m + s)
        cons.append(cp.abs(x[n][lo:, 1]) <= par.com_y_limit_m + s)
    if not prob.has_slack:
        cons.append(s == 0)
    M = par.big_m
    for j in range(S):
        cons.append(cp.sum(mu[j, :nf]) == 1)
        for i, fh in enumerate(prob.footholds):
            relax = M * (1 - mu[j, i])
            cons.append(fh.F @ p[j, :2] <= fh.c + relax)
            cons.append(fh.normal @ p[j] <= fh.offset + relax)
            cons.append(-(fh.normal @ p[j]) <= -fh.offset + relax)
        dy = p[j, 1] - (p[j - 1, 1] if j > 0 else 0.0)
        if prob.sides[j] == "left":
            cons.append(dy <= -par.no_crossing_margin_m)
        else:
            cons.append(dy >= par.no_crossing_margin_m)
        if par.max_step_length_m is not None:
            dx = p[j, 0] - (p[j - 1, 0] if j > 0 else 0.0)
            cons.append(cp.abs(dx) <= par.max_step_length_m)
    if S and prob.eos_center is not None:
        cons.append(cp.abs(p[0, :2] - prob.eos_center) <= par.end_of_swing_box_m)
    W = _weights(prob)
    terms = []
    for n in range(N):
        for k in range(K):
            if np.any(W[n, k]):
                terms.append(cp.quad_form(x[n][k] - prob.x_ref[n, k], W[n, k]))
    terms.append(par.r_weight * cp.sum_squares(u))
    if prob.has_slack:
        terms.append(par.com_box_slack_weight * cp.square(s))
    problem = cp.Problem(cp.Minimize(cp.sum(terms)), cons)
    t0 = time.perf_counter()
    problem.solve(solver=solver, **solver_opts)
    elapsed = time.perf_counter() - t0
    if problem.status in ("optimal", "optimal_inaccurate") and p.value is not None:
        steps = np.array(p.value)[:S].copy()
        mu_val = np.asarray(mu.value)
        assign = tuple(int(np.argmax(mu_val[j, :nf])) for j in range(S))
        return BackendResult(True, float(problem.value), steps, assign, elapsed, problem.status)
    return BackendResult(False, float("inf"), None, None, elapsed, str(problem.status))


def solve_brute_force(prob: MPFCProblem) -> BackendResult:
    """Enumerate every foothold assignment; solve each QP with all rows (DAQP)."""
    cond = condense(prob)
    miqp = cond.miqp
    S, nf = prob.n_steps, len(prob.footholds)
    best, best_a, best_z = float("inf"), None, None
    t0 = time.perf_counter()
    for assign in itertools.product(range(nf), repeat=S):
        z, cost = solve_assignment(miqp, assign)
        if z is not None and cost < best:
            best, best_a, best_z = cost, assign, z
    elapsed = time.perf_counter() - t0
    if best_z is None or best_a is None:
        return BackendResult(False, float("inf"), None, None, elapsed,
                             "every assignment infeasible")
    steps = np.zeros((S, 3))
    for j, a in enumerate(best_a):
        steps[j, :2] = best_z[cond.p_cols[j]]
        steps[j, 2] = prob.footholds[a].height_at(steps[j, :2])
    return BackendResult(True, best, steps, tuple(best_a), elapsed, "enumerated")


@dataclass(frozen=True)
class Instance:
    """One seeded MPFC query (world frame)."""

    x0: np.ndarray
    stance_foot: np.ndarray
    stance_side: str
    footholds: list[ConvexFoothold]
    v_des: np.ndarray
    t_remaining_s: float
    yaw_rad: float


def _tilted(xy: np.ndarray, centre_z: float, tilt: np.ndarray, fid: int) -> ConvexFoothold:
    n = np.array([-tilt[0], -tilt[1], 1.0])
    n /= np.linalg.norm(n)
    c = xy.mean(axis=0)
    offset = float(n @ np.array([c[0], c[1], centre_z]))
    return ConvexFoothold.from_polygon(xy, normal=n, offset=offset, foothold_id=fid)


def random_terrain(
    rng: np.random.Generator,
    n_footholds: int,
    path_points: np.ndarray,
    *,
    kind: str = "stones",
    yaw_rad: float = 0.0,
) -> list[ConvexFoothold]:
    """Seeded random footholds around a walking path.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_footholds : int
    path_points : (k, 2) array
        World xy points the footholds scatter around (the reference steps).
    kind : {"stones", "stairs"}
        ``"stones"``: convex stepping stones (random rotated rectangles or
        pentagons, 0.15-0.5 m, heights +-0.15 m, tilt up to ~6 degrees)
        scattered within 0.6 m of the path. ``"stairs"``: treads 0.25-0.4 m
        deep across the walking direction, rising 0-0.15 m each, split
        laterally into pieces, plus stones when there are more footholds
        than treads.
    yaw_rad : float
        Walking direction (the stairs are perpendicular to it).
    """
    out: list[ConvexFoothold] = []
    R2 = rot_z(yaw_rad)[:2, :2]
    if kind == "stairs":
        n_treads = max(1, min(n_footholds, int(rng.integers(2, 6))))
        start = path_points[0] + R2 @ np.array([-0.3, 0.0])
        s, z = 0.0, 0.0
        for t in range(n_treads):
            depth = rng.uniform(0.25, 0.4)
            width = rng.uniform(0.8, 1.4)
            y0 = rng.uniform(-0.2, 0.2)
            local = np.array([[s, y0 - width / 2], [s + depth, y0 - width / 2],
                              [s + depth, y0 + width / 2], [s, y0 + width / 2]])
            xy = start + local @ R2.T
            out.append(_tilted(xy, z, np.zeros(2), fid=100 + t))
            s += depth + rng.uniform(0.0, 0.06)
            z += rng.uniform(0.0, 0.15)
    while len(out) < n_footholds:
        centre = path_points[rng.integers(len(path_points))] + rng.uniform(-0.6, 0.6, 2)
        size = rng.uniform(0.15, 0.5, 2)
        ang = rng.uniform(0, math.pi)
        if rng.random() < 0.5:
            local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * size / 2
        else:
            th = np.sort(rng.uniform(0, 2 * math.pi, 5))
            local = np.column_stack([np.cos(th), np.sin(th)]) * size / 2
        xy = centre + local @ rot_z(ang)[:2, :2].T
        area = 0.5 * abs(np.dot(xy[:, 0], np.roll(xy[:, 1], -1))
                         - np.dot(xy[:, 1], np.roll(xy[:, 0], -1)))
        if area < 1e-3:
            continue
        out.append(_tilted(xy, rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1, 2),
                           fid=len(out)))
    return out[:n_footholds]


def random_instance(rng: np.random.Generator, mpfc: MPFC, n_footholds: int,
                    kind: str | None = None) -> Instance:
    """A seeded random query for ``mpfc`` with ``n_footholds`` footholds."""
    p = mpfc.params
    side = "left" if rng.random() < 0.5 else "right"
    v = np.array([rng.uniform(0.0, 0.6), rng.uniform(-0.2, 0.2)])
    t_rem = float(rng.uniform(0.02, p.t_ss_s))
    yaw = float(rng.uniform(-math.pi, math.pi))
    foot = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-0.1, 0.1)])
    x0 = mpfc.reference_state(side, v, t_rem)
    x0 = x0 + rng.normal(0, 1, 4) * np.array([0.03, 0.03, 1.5, 1.5])
    R = rot_z(yaw)
    prob_ref = mpfc.build_problem(x0, foot, side, [], v, t_rem, yaw_rad=yaw)
    path = foot[:2] + prob_ref.p_ref[:, :2] @ R[:2, :2].T
    path = np.vstack([foot[:2], path])
    kind = kind if kind is not None else ("stairs" if rng.random() < 0.4 else "stones")
    fhs = random_terrain(rng, n_footholds, path, kind=kind, yaw_rad=yaw)
    return Instance(x0, foot, side, fhs, v, t_rem, yaw)
