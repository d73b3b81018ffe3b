"""Operational space controller: an inverse-dynamics QP every control tick.

Acosta & Posa 2023, section "Output Tracking via Operational Space Control";
the QP follows the authors' earlier Cassie OSC (Yang & Posa 2021), with the
tasks and gains listed in ANCHOR_FACTS.

Decision variables ``x = [qdd (nv), lambda (3 nc)]``: generalised
accelerations and world-frame contact forces at the active toe and heel
points. Joint torques are eliminated through the actuated rows of the
equations of motion, ``tau = (M qdd + h - Jc^T lambda)[actuated]``, and the
unactuated floating-base rows become six equality constraints. Then::

    minimise   sum_i || W_i^(1/2) (J_i qdd + Jdot_i v - a_i) ||^2      (PD tasks)
             + w_c || Jc qdd + Jdot_c v ||^2                           (soft contact)
             + w_ff (tau_ankle - tau_ff)^2                             (MPFC ankle torque)
             + small regularisation on qdd, lambda, tau
    s.t.       floating-base rows of the dynamics
               lambda_z >= 0, |lambda_x|, |lambda_y| <= mu lambda_z    (friction pyramids)
               -tau_max <= tau <= tau_max

The contact constraint is a penalty (a slack with weight ``w_c``, 8000 as in
the authors' code), so an impact or a foot that is still sliding never makes
the QP infeasible. ``a_i = a_ff + Kp e + Kd e_dot`` for each task.

Solver: DAQP on the dense QP (22-28 variables), which measured faster than
OSQP here (see :func:`solve_qp` and ``docs/walking.md``); OSQP is available
with ``solver="osqp"`` (warm-started, the authors' settings).

Dynamics come from pinocchio (:class:`WholeBodyModel`): mass matrix,
nonlinear effects, frame and CoM Jacobians and ``Jdot v``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import daqp
import numpy as np
import pinocchio as pin

from controller_client.robot import RobotError, RobotSample
from controller_client.swing import SwingTrajectory
from foothold_api.config import check_choice, check_nonnegative, check_positive
from foothold_api.errors import ConfigError

__all__ = [
    "TaskGains",
    "OscConfig",
    "TaskTerm",
    "ContactTerm",
    "OscResult",
    "WholeBodyModel",
    "OscQP",
    "OscReference",
    "BipedOsc",
    "solve_qp",
    "yaw_rotation",
]

logger = logging.getLogger(__name__)

_EYE3 = np.eye(3)
_SIDES = ("left", "right")


@dataclass(frozen=True)
class TaskGains:
    """Weight, proportional and derivative gain of a task, one entry per task axis."""

    weight: tuple[float, ...]
    kp: tuple[float, ...]
    kd: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.weight)
        if not (len(self.kp) == n == len(self.kd)) or n == 0:
            raise ConfigError("TaskGains: weight, kp and kd need the same non-zero length")
        for name in ("weight", "kp", "kd"):
            for v in getattr(self, name):
                check_nonnegative("TaskGains", name, v)
        object.__setattr__(self, "_w", np.array(self.weight, dtype=np.float64))
        object.__setattr__(self, "_kp", np.array(self.kp, dtype=np.float64))
        object.__setattr__(self, "_kd", np.array(self.kd, dtype=np.float64))
        object.__setattr__(self, "_kp0", float(self.kp[0]))
        object.__setattr__(self, "_kd0", float(self.kd[0]))
        object.__setattr__(self, "_kpkd", tuple((float(p), float(d))
                                                for p, d in zip(self.kp, self.kd, strict=True)))

    def accel(self, err: np.ndarray, derr: np.ndarray, ff: np.ndarray | float = 0.0
              ) -> np.ndarray:
        """``ff + Kp err + Kd derr``."""
        return ff + self._kp * err + self._kd * derr  # type: ignore[attr-defined, no-any-return]

    def accel1(self, err: float, derr: float) -> np.ndarray:
        """(1,) ``Kp err + Kd derr`` of a one-axis task from scalars.

        The same floating-point operations as :meth:`accel` on (1,) arrays with
        ``ff = 0``, without building the arrays.
        """
        return np.array([0.0 + self._kp0 * err + self._kd0 * derr])  # type: ignore[attr-defined]

    def accel_seq(self, err: Sequence[float], derr: Sequence[float],
                  ff: Sequence[float] | None = None) -> np.ndarray:
        """(n,) ``ff + Kp err + Kd derr`` from n floats each (``ff`` None: zero).

        The same floating-point operations, in the same order, as :meth:`accel` on
        (n,) arrays, in Python floats: cheaper than four array operations for the
        two or three axes of a task.
        """
        kpkd: tuple[tuple[float, float], ...] = self._kpkd  # type: ignore[attr-defined]
        if ff is None:
            return np.array([0.0 + kp * e + kd * d
                             for (kp, kd), e, d in zip(kpkd, err, derr, strict=True)])
        return np.array([f + kp * e + kd * d
                         for (kp, kd), e, d, f in zip(kpkd, err, derr, ff, strict=True)])

    @property
    def w(self) -> np.ndarray:
        """Weights as an array."""
        return self._w  # type: ignore[attr-defined, no-any-return]


def _g(w: tuple[float, ...], kp: tuple[float, ...], kd: tuple[float, ...]) -> TaskGains:
    return TaskGains(w, kp, kd)


@dataclass(frozen=True)
class OscConfig:
    """OSC tasks, contact model and solver.

    Starting point: the authors' simulation gains (issue 9, ANCHOR_FACTS):
    CoM z (10, 100, 6); pelvis roll / pitch weights 2 / 4, Kp 200, Kd 10;
    pelvis yaw rate (weight 0.02, Kd 4); swing foot weights (4, 4, 2),
    Kp (220, 180, 180), Kd (4, 3.5, 3.5); swing toe (1, 1500, 10); swing hip
    yaw (2, 40, 2); soft contact weight 8000; friction 1.0 in simulation.
    The weights and proportional gains are kept except where noted; the
    derivative gains are raised to near critical damping (Kd ~ 2 sqrt(Kp))
    because this rigid biped has no leaf springs to damp the tasks: with the
    authors' Kd (damping ratio 0.13-0.3) the swing foot overshot laterally
    by 1-2 cm at touchdown, and the lateral ALIP gait widened step after
    step. The swing-foot Kp is raised to 400 so the foot lands within ~1 cm
    of the MPFC footstep. Contacts: weight 1e5 and friction 0.5 (see
    ``contact_weight`` and ``friction_coefficient``).

    Parameters
    ----------
    pelvis_yaw_rate : TaskGains
        Yaw-rate task with heading feedback: ``kd`` on the rate error, ``kp``
        on the error from the integrated heading command. The authors' code
        uses weight 0.02, Kp 0, Kd 4 (rate only); on this biped heading
        drifted by tens of degrees in 10 s with those, hence the defaults.
    knee_floor : TaskGains
        One-sided knee task of ``OscReference.knee_floor_rad``: while a knee is
        flexed less than the floor it is driven back to it (PD on the joint,
        the one direction in which a straight leg's hip cannot be moved by the
        Cartesian tasks: at full extension the leg length's Jacobian is zero).
    com_xy : TaskGains
        Horizontal CoM task, used only while standing before the first step
        (the ALIP leaves the CoM to the footsteps once walking).
    ds_split_weight : float
        Weight (1/N^2) of the double-stance load-transfer term that makes the
        share of vertical force on the new stance foot grow linearly over
        double stance: the CoP profile the MPFC's first-order-hold reset map
        assumes (paper eq. ``cop_input``).
    alip_com_weight : float
        Weight of the single-stance task asking the horizontal CoM
        acceleration to be the ALIP's, ``g / H (c - p)_xy`` plus the ankle
        torque's share (paper eq. ``alip``). Without it the horizontal CoM
        acceleration is left to the regularisation, and a flat sole lets the
        QP trade it for centroidal angular momentum the MPFC does not model.
    friction_coefficient : float
        mu of the friction pyramids: 0.5, half the simulator's 1.0, as margin
        for PyBullet's pyramid approximation and the few contact points of a
        blade foot (with 1.0 the stance foot slipped in yaw).
    contact_weight : float
        Weight of the soft contact-acceleration penalty (the authors' 8000
        let the QP trade a sliding stance foot for task tracking here; 1e5
        keeps the foot planted while still never making the QP infeasible).
    ankle_ff_weight : float
        Weight pulling the stance ankle torque to the MPFC's feed-forward.
    stance_ankle_torque_limit_nm : float
        Stance-ankle torque limit (the MPFC assumes 5 N m, paper section
        "State, Input, and Footstep Limits"); other joints use the robot's.
    qdd_reg, force_reg, torque_reg : float
        Regularisation weights.
    solver : {"daqp", "osqp"}
    """

    com_z: TaskGains = field(default_factory=lambda: _g((10.0,), (100.0,), (20.0,)))
    pelvis_roll_pitch: TaskGains = field(
        default_factory=lambda: _g((2.0, 4.0), (200.0, 200.0), (25.0, 25.0)))
    pelvis_yaw_rate: TaskGains = field(default_factory=lambda: _g((1.0,), (30.0,), (8.0,)))
    swing_foot: TaskGains = field(
        default_factory=lambda: _g((4.0, 4.0, 2.0), (400.0, 400.0, 400.0), (35.0, 35.0, 35.0)))
    swing_toe: TaskGains = field(default_factory=lambda: _g((1.0,), (1500.0,), (70.0,)))
    hip_yaw: TaskGains = field(default_factory=lambda: _g((2.0,), (40.0,), (2.0,)))
    knee_floor: TaskGains = field(default_factory=lambda: _g((20.0,), (300.0,), (35.0,)))
    com_xy: TaskGains = field(
        default_factory=lambda: _g((10.0, 10.0), (60.0, 60.0), (15.0, 15.0)))
    ds_split_weight: float = 0.01
    alip_com_weight: float = 5.0
    friction_coefficient: float = 0.5
    contact_weight: float = 1e5
    ankle_ff_weight: float = 1e-3
    stance_ankle_torque_limit_nm: float = 5.0
    qdd_reg: float = 1e-4
    force_reg: float = 1e-6
    torque_reg: float = 1e-6
    solver: str = "daqp"

    def __post_init__(self) -> None:
        o = "OscConfig"
        for name, n in (("com_z", 1), ("pelvis_roll_pitch", 2), ("pelvis_yaw_rate", 1),
                        ("swing_foot", 3), ("swing_toe", 1), ("hip_yaw", 1), ("com_xy", 2),
                        ("knee_floor", 1)):
            g = getattr(self, name)
            if not isinstance(g, TaskGains) or len(g.weight) != n:
                raise ConfigError(f"{o}.{name}: expected TaskGains with {n} axes")
        check_positive(o, "friction_coefficient", self.friction_coefficient)
        check_positive(o, "contact_weight", self.contact_weight)
        check_nonnegative(o, "ankle_ff_weight", self.ankle_ff_weight)
        check_nonnegative(o, "ds_split_weight", self.ds_split_weight)
        check_nonnegative(o, "alip_com_weight", self.alip_com_weight)
        check_positive(o, "stance_ankle_torque_limit_nm", self.stance_ankle_torque_limit_nm)
        for name in ("qdd_reg", "force_reg", "torque_reg"):
            check_positive(o, name, getattr(self, name))
        check_choice(o, "solver", self.solver, ("daqp", "osqp"))


@dataclass
class TaskTerm:
    """One weighted acceleration task ``J qdd + jdot_v ~ accel``.

    Shapes: ``jacobian`` (k, nv), ``jdot_v``, ``accel``, ``weight`` (k,).
    """

    name: str
    jacobian: np.ndarray
    jdot_v: np.ndarray
    accel: np.ndarray
    weight: np.ndarray


@dataclass
class ContactTerm:
    """An active contact.

    A *point* contact has a world-frame linear Jacobian (3, nv), ``Jdot v``
    (3,) and a force (3,) in a friction pyramid. A *flat-foot* contact
    (``half_length_m > 0``) has the world-aligned 6D Jacobian (6, nv) of the
    sole-centre frame, ``Jdot v`` (6,), and a wrench ``[f; m]`` (6,, world
    axes, moment about the frame origin) with the force in a friction
    pyramid, the centre of pressure inside the ``2 half_length x 2
    half_width`` sole and the yaw moment bounded by ``mu half_width f_z``;
    ``rotation`` (3, 3) is the sole frame's orientation.
    """

    name: str
    jacobian: np.ndarray
    jdot_v: np.ndarray
    half_length_m: float = 0.0
    half_width_m: float = 0.0
    rotation: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """Number of force variables (3 or 6)."""
        return 6 if self.half_length_m > 0 else 3


class OscResult:
    """Outcome of one OSC tick.

    ``torques`` (na,) in actuated-joint order, N m; ``qdd`` (nv,);
    ``forces`` (sum of contact dims,) world-frame contact forces and
    moments in contact order (3 per point, 6 per flat foot); ``status`` is "ok" or
    the solver's failure reason (torques are then the gravity-free fallback
    of the last good solve, see :class:`OscQP`); ``cost`` the QP objective
    ``0.5 x'Hx + f'x`` at the solution (NaN on failure).

    ``cost`` may be given as ``cost_terms = (x, H, f)`` instead: it is then
    evaluated on first access (the control loop never reads it).
    """

    __slots__ = ("torques", "qdd", "forces", "status", "_cost", "_cost_terms")

    def __init__(self, torques: np.ndarray, qdd: np.ndarray, forces: np.ndarray, status: str,
                 cost: float = math.nan, *,
                 cost_terms: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        self.torques = torques
        self.qdd = qdd
        self.forces = forces
        self.status = status
        self._cost = None if cost_terms is not None else float(cost)
        self._cost_terms = cost_terms

    @property
    def cost(self) -> float:
        """QP objective at the solution."""
        if self._cost is None:
            x, h, f = self._cost_terms  # type: ignore[misc]
            self._cost = float(0.5 * x @ h @ x + f @ x)
            self._cost_terms = None
        return self._cost

    def __repr__(self) -> str:
        return (f"OscResult(torques={self.torques!r}, qdd={self.qdd!r}, forces={self.forces!r},"
                f" status={self.status!r}, cost={self.cost!r})")


def solve_qp(h: np.ndarray, f: np.ndarray, a: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             n_eq: int, solver: str = "daqp", osqp_state: dict | None = None
             ) -> tuple[np.ndarray | None, str]:
    """Solve ``min 0.5 x'Hx + f'x  s.t. lo <= A x <= hi`` (the first ``n_eq`` rows equalities).

    Returns ``(x, "ok")`` or ``(None, reason)``. With ``solver="osqp"`` a
    dict ``osqp_state`` keeps the solver between calls (warm start; it is
    set up again when the problem size changes).
    """
    if solver == "daqp":
        sense = np.zeros(a.shape[0], dtype=np.int32)
        sense[:n_eq] = 5
        return _daqp_solve(h, f, a, lo, hi, sense)
    import osqp
    from scipy import sparse

    st = osqp_state if osqp_state is not None else {}
    n, m = h.shape[0], a.shape[0]
    # Dense patterns (every upper-triangular entry of P, every entry of A), so numeric
    # updates never change the sparsity structure OSQP factorised.
    iu = np.triu_indices(n)
    order_p = np.lexsort((iu[0], iu[1]))  # CSC: column-major
    rows_p, cols_p = iu[0][order_p], iu[1][order_p]
    px = h[rows_p, cols_p]
    ax = a.T.ravel()  # column-major values of A
    if st.get("shape") != (n, m):
        p = sparse.csc_matrix((px, (rows_p, cols_p)), shape=(n, n))
        p.data[:] = px
        a_csc = sparse.csc_matrix(
            (ax, (np.tile(np.arange(m), n), np.repeat(np.arange(n), m))), shape=(m, n))
        a_csc.data[:] = ax
        solver_obj = osqp.OSQP()
        solver_obj.setup(p, f, a_csc, lo, hi, rho=1e-4, eps_abs=1e-6, eps_rel=1e-6,
                         warm_starting=True, polishing=True, verbose=False, max_iter=50000)
        st.update(shape=(n, m), solver=solver_obj)
    else:
        solver_obj = st["solver"]
        solver_obj.update(Px=px, Ax=ax, q=f, l=lo, u=hi)
    res = solver_obj.solve(raise_error=False)
    status = str(res.info.status)
    if res.x is None or "solved" not in status or "inaccurate" in status:
        return None, f"osqp {status}"
    return np.asarray(res.x), "ok"


_BIG = 1e20  # DAQP and OSQP take large finite numbers for "no bound"


class _QPLayout(NamedTuple):
    """What :class:`OscQP` builds once per contact set: variable offsets, the number of
    variables, the vertical-force columns, the first torque-limit row, the constraint
    matrix with its constant rows (point-contact friction pyramids), the bounds (2, m)
    with the constant friction bounds, the flat-foot contacts and their first rows,
    DAQP's constraint types (equalities first) and the regularisation added to the
    Hessian's diagonal (n,)."""

    offs: list[int]
    n: int
    fz_cols: list[int]
    r_torque: int
    a: np.ndarray
    bounds: np.ndarray
    flat_rows: tuple[tuple[int, int], ...]
    sense: np.ndarray
    reg_diag: np.ndarray


def _daqp_solve(h: np.ndarray, f: np.ndarray, a: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                sense: np.ndarray) -> tuple[np.ndarray | None, str]:
    """:func:`solve_qp` with DAQP and a prepared ``sense`` (DAQP does not modify its inputs)."""
    x, _fval, flag, _info = daqp.solve(h, f, a, hi, lo, sense)
    if flag < 1:
        return None, f"daqp exit flag {flag}"
    return np.asarray(x), "ok"


class OscQP:
    """The OSC quadratic program, assembled from dynamics, contacts and tasks.

    Parameters
    ----------
    n_v : int
        Number of generalised velocities.
    actuated_v : sequence of int
        Velocity indices of the actuated joints, in torque order.
    torque_limits_nm : (na,) array
    config : OscConfig
    floating_base : bool
        Whether velocity rows 0..5 are an unactuated free flyer.
    """

    def __init__(self, n_v: int, actuated_v: Sequence[int] | np.ndarray,
                 torque_limits_nm: np.ndarray,
                 config: OscConfig, floating_base: bool) -> None:
        self.nv = n_v
        self.act = np.asarray(actuated_v, dtype=np.int64)
        self.tau_max = np.asarray(torque_limits_nm, dtype=np.float64)
        if self.tau_max.shape != self.act.shape:
            raise ConfigError("OscQP: one torque limit per actuated joint")
        self.config = config
        self.floating = floating_base
        self._osqp: dict = {}
        self.last_torques = np.zeros(len(self.act))
        self._layouts: dict[tuple, _QPLayout] = {}
        # The actuated rows as a slice when they are contiguous (the free-flyer biped's
        # are 6..nv): a view instead of a fancy-indexed copy, same values.
        na = len(self.act)
        a0 = int(self.act[0]) if na else 0
        contiguous = na > 0 and np.array_equal(self.act, np.arange(a0, a0 + na))
        self._act_slice = slice(a0, a0 + na) if contiguous else None

    @staticmethod
    def _pyramid(mu: float) -> np.ndarray:
        """(5, 3) rows ``[f_z >= 0; +-f_x - mu f_z <= 0; +-f_y - mu f_z <= 0]`` (world axes)."""
        return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, -mu], [-1.0, 0.0, -mu],
                         [0.0, 1.0, -mu], [0.0, -1.0, -mu]])

    def solve(self, mass: np.ndarray, bias: np.ndarray, contacts: Sequence[ContactTerm],
              tasks: Sequence[TaskTerm], torque_target: Mapping[int, float] | None = None,
              torque_limits_nm: np.ndarray | None = None,
              force_split: tuple[Sequence[int], float] | None = None) -> OscResult:
        """Solve one tick.

        Parameters
        ----------
        mass : (nv, nv) array
            Joint-space mass matrix M.
        bias : (nv,) array
            Nonlinear effects h (Coriolis, centrifugal, gravity).
        contacts : sequence of ContactTerm
            Active point contacts.
        tasks : sequence of TaskTerm
        torque_target : mapping actuated index -> N m, optional
            Feed-forward torques pulled towards with ``ankle_ff_weight``.
        torque_limits_nm : (na,) array, optional
            Limits for this tick (defaults to the constructor's).
        force_split : (contact indices, alpha), optional
            Pull the vertical force on those contacts to ``alpha`` times the
            total vertical force (weight ``ds_split_weight``).
        """
        cfg = self.config
        nv, nc = self.nv, len(contacts)
        mu = cfg.friction_coefficient
        lay = self._layout(tuple((c.dim, c.rotation is None) for c in contacts), mu)
        offs, n, fz_cols, r0 = lay.offs, lay.n, lay.fz_cols, lay.r_torque
        act = self.act if self._act_slice is None else self._act_slice
        tau_max = self.tau_max if torque_limits_nm is None else torque_limits_nm
        if nc:
            jc = np.concatenate([c.jacobian for c in contacts])
            jcdv = np.concatenate([c.jdot_v for c in contacts])
        else:
            jc, jcdv = np.zeros((0, nv)), np.zeros(0)
        # tau = T x + t0 with T = [M_act, -Jc_act^T]
        na = len(self.act)
        t_mat = np.empty((na, n))
        neg_jc = -jc
        t_mat[:, :nv] = mass[act]
        t_mat[:, nv:] = neg_jc[:, act].T
        t0 = bias[act]
        hq = cfg.torque_reg * (t_mat.T @ t_mat)
        fq = cfg.torque_reg * (t_mat.T @ t0)
        hv = hq[:nv, :nv]  # a view: the qdd block
        if tasks:
            j_all = np.concatenate([t.jacobian for t in tasks])
            w_all = np.concatenate([t.weight for t in tasks])
            e_all = np.concatenate([t.jdot_v for t in tasks]) - np.concatenate(
                [t.accel for t in tasks])
            jw = j_all * w_all[:, None]
            hv += j_all.T @ jw
            fq[:nv] += jw.T @ e_all
        if nc:
            jcw = cfg.contact_weight * jc.T
            hv += jcw @ jc
            fq[:nv] += jcw @ jcdv
        diag = hq.reshape(-1)[::n + 1]  # a writable view of the diagonal (hq is C-ordered)
        diag += lay.reg_diag  # qdd_reg on the qdd entries, force_reg on the forces'
        if torque_target:
            for i, target in torque_target.items():
                row = t_mat[i]
                hq += cfg.ankle_ff_weight * (row[:, None] * row)
                fq += cfg.ankle_ff_weight * (t0[i] - target) * row
        if force_split is not None and nc:
            idx, alpha = force_split
            row = np.zeros(n)
            row[fz_cols] = -alpha
            for k in idx:
                row[fz_cols[k]] += 1.0
            hq += cfg.ds_split_weight * (row[:, None] * row)
        hq *= 2.0
        fq *= 2.0
        n_eq = 6 if self.floating else 0
        # Constant rows (friction pyramids of point contacts) and bounds come from the layout.
        a = lay.a.copy()
        bounds = lay.bounds.copy()
        lo_v, hi_v = bounds[0], bounds[1]
        if self.floating:
            a[:6, :nv] = mass[:6]
            a[:6, nv:] = neg_jc[:, :6].T
            lo_v[:6] = hi_v[:6] = -bias[:6]
        for k, row0 in lay.flat_rows:
            c = contacts[k]
            o = nv + offs[k]
            # Rows on the contact's own variables (local frame: f_l = R^T f, m_l = R^T m).
            r_t = np.asarray(c.rotation).T
            fz = r_t[2]
            small = a[row0:row0 + 11, o:o + 6]
            small[0, :3] = fz
            small[1, :3] = r_t[0] - mu * fz
            small[2, :3] = -r_t[0] - mu * fz
            small[3, :3] = r_t[1] - mu * fz
            small[4, :3] = -r_t[1] - mu * fz
            lx, wy = c.half_length_m, c.half_width_m
            small[5, 3:], small[5, :3] = r_t[0], -wy * fz  # roll: CoP across the sole
            small[6, 3:], small[6, :3] = -r_t[0], -wy * fz
            small[7, 3:], small[7, :3] = r_t[1], -lx * fz  # pitch: CoP along the sole
            small[8, 3:], small[8, :3] = -r_t[1], -lx * fz
            small[9, 3:], small[9, :3] = r_t[2], -mu * wy * fz  # yaw friction moment
            small[10, 3:], small[10, :3] = -r_t[2], -mu * wy * fz
        a[r0:] = t_mat
        neg_tau_max = -tau_max
        np.subtract(neg_tau_max, t0, out=lo_v[r0:])
        np.subtract(tau_max, t0, out=hi_v[r0:])
        # DAQP and OSQP take large finite numbers for "no bound" (what np.clip did, without
        # its Python wrappers: clip(x, lo, hi) is max then min)
        np.maximum(bounds, -_BIG, out=bounds)
        np.minimum(bounds, _BIG, out=bounds)
        if cfg.solver == "daqp":
            x, status = _daqp_solve(hq, fq, a, lo_v, hi_v, lay.sense)
        else:
            x, status = solve_qp(hq, fq, a, lo_v, hi_v, n_eq, cfg.solver, self._osqp)
        if x is None and cfg.solver == "daqp":
            # DAQP can cycle on a degenerate active set (exit flag -2, seen at hard impacts);
            # OSQP, a different algorithm, solves the same QP.
            logger.info("OSC QP: %s, retrying with OSQP", status)
            x, status2 = solve_qp(hq, fq, a, lo_v, hi_v, n_eq, "osqp", self._osqp)
            status = status2 if x is not None else f"{status}; {status2}"
        if x is None:
            logger.warning("OSC QP failed (%s): holding the last torques", status)
            return OscResult(self.last_torques.copy(), np.zeros(nv), np.zeros(n - nv), status,
                             math.nan)
        tau = t_mat @ x + t0
        np.maximum(tau, neg_tau_max, out=tau)  # np.clip(tau, -tau_max, tau_max)
        np.minimum(tau, tau_max, out=tau)
        self.last_torques = tau
        return OscResult(tau, x[:nv], x[nv:], status, cost_terms=(x, hq, fq))

    def _layout(self, key: tuple[tuple[int, bool], ...], mu: float) -> _QPLayout:
        """The constant part of the QP for one contact set (cached: a walk has a few)."""
        cfg = self.config
        full_key = (key, mu, cfg.qdd_reg, cfg.force_reg)
        got = self._layouts.get(full_key)
        if got is not None:
            return got
        nv = self.nv
        offs = [0]
        for d, _ in key:
            offs.append(offs[-1] + d)
        n = nv + offs[-1]
        n_eq = 6 if self.floating else 0
        n_fric = sum(5 if d == 3 else 11 for d, _ in key)
        m_rows = n_eq + n_fric + len(self.act)
        a = np.zeros((m_rows, n))
        bounds = np.zeros((2, m_rows))
        flat_rows = []
        r0 = n_eq
        for k, (d, point) in enumerate(key):
            o = nv + offs[k]
            k_rows = 5 if d == 3 else 11
            if point:
                a[r0:r0 + 5, o:o + 3] = self._pyramid(mu)
            else:
                flat_rows.append((k, r0))
            bounds[0, r0:r0 + k_rows] = -_BIG
            bounds[1, r0:r0 + k_rows] = 0.0
            bounds[0, r0], bounds[1, r0] = 0.0, _BIG
            r0 += k_rows
        sense = np.zeros(m_rows, dtype=np.int32)
        sense[:n_eq] = 5
        reg = np.full(n, cfg.force_reg)
        reg[:nv] = cfg.qdd_reg
        got = _QPLayout(offs, n, [nv + offs[k] + 2 for k in range(len(key))], r0, a, bounds,
                        tuple(flat_rows), sense, reg)
        self._layouts[full_key] = got
        return got


class WholeBodyModel:
    """pinocchio model of a URDF with robot joint names mapped to q / v indices.

    Parameters
    ----------
    urdf_xml : str
        URDF text.
    joint_names : sequence of str
        The robot's actuated joints, in torque order (all must be 1-DoF).
    floating_base : bool
        Add a free-flyer root joint.
    """

    def __init__(self, urdf_xml: str, joint_names: Sequence[str], floating_base: bool = True
                 ) -> None:
        if floating_base:
            self.model = pin.buildModelFromXML(urdf_xml, pin.JointModelFreeFlyer())
        else:
            self.model = pin.buildModelFromXML(urdf_xml)
        self.data = self.model.createData()
        self.floating = floating_base
        self.joint_names = tuple(joint_names)
        qi, vi = [], []
        for name in self.joint_names:
            if not self.model.existJointName(name):
                raise RobotError(f"joint {name!r} not in the URDF")
            j = self.model.joints[self.model.getJointId(name)]
            if j.nq != 1 or j.nv != 1:
                raise RobotError(f"joint {name!r} is not a 1-DoF joint")
            qi.append(j.idx_q)
            vi.append(j.idx_v)
        self.q_index = np.array(qi)
        self.v_index = np.array(vi)
        self.nv = self.model.nv
        self.total_mass_kg = float(pin.computeTotalMass(self.model))
        self.q = pin.neutral(self.model)
        self.v = np.zeros(self.nv)
        self._lower = np.tri(self.nv, self.nv, -1, dtype=bool)  # strictly below the diagonal
        self._order_names: tuple[str, ...] | None = None  # joint order of the last sample
        self._order = np.zeros(0, dtype=np.intp)
        self._order_is_identity = False
        self._neutral = pin.neutral(self.model)
        # q / v indices of the joints as two slices when each is one contiguous block.
        nj = len(qi)
        q0, v0 = (qi[0], vi[0]) if nj else (0, 0)
        self._qv_slices = ((slice(q0, q0 + nj), slice(v0, v0 + nj))
                           if nj and qi == list(range(q0, q0 + nj))
                           and vi == list(range(v0, v0 + nj)) else None)

    def frame_id(self, name: str) -> int:
        """pinocchio frame id of ``name``."""
        if not self.model.existFrame(name):
            raise RobotError(f"frame {name!r} not in the URDF")
        return int(self.model.getFrameId(name))

    def set_state(self, q: np.ndarray, v: np.ndarray) -> None:
        """Set the configuration (nq,) and velocity (nv,) and compute every quantity."""
        self.q = np.asarray(q, dtype=np.float64)
        self.v = np.asarray(v, dtype=np.float64)
        m, d = self.model, self.data
        # computeAllTerms also runs the forward kinematics to the joint accelerations at
        # zero qdd (data.a: the bias accelerations ``Jdot v`` is read from), the same numbers
        # as forwardKinematics(q, v, 0) (tests/controller_client/test_osc.py), so a second
        # kinematics pass is not needed.
        pin.computeAllTerms(m, d, self.q, self.v)
        pin.updateFramePlacements(m, d)
        # From the kinematics just computed (the (q, v, a) overload would run them again);
        # the subtree CoMs are not used.
        pin.centerOfMass(m, d, pin.KinematicLevel.ACCELERATION, False)

    def set_from_sample(self, s: RobotSample) -> None:
        """Set the state from a robot reading (world-frame base velocities)."""
        q = self._neutral.copy()
        v = np.zeros(self.nv)
        if self.floating:
            r = s.base_rotation
            quat = s.base_quat_wxyz
            q[0:3] = s.base_position
            q[3:6] = quat[1:4]  # pinocchio: (x, y, z, w)
            q[6] = quat[0]
            v[0:3] = r.T @ s.base_linear_velocity
            v[3:6] = r.T @ s.base_angular_velocity
        names = s.joint_names
        if names != self._order_names:  # a backend sends the same names every tick
            idx = {n: i for i, n in enumerate(names)}
            try:
                order = np.array([idx[n] for n in self.joint_names], dtype=np.intp)
            except KeyError as exc:
                raise RobotError(f"robot sample lacks joint {exc}") from None
            self._order = order
            self._order_names = tuple(names)
            # Same order and one block of q / v: slices instead of fancy indexing.
            self._order_is_identity = (len(names) == len(order)
                                       and np.array_equal(order, np.arange(len(order))))
        if self._order_is_identity and self._qv_slices is not None:
            qs, vs = self._qv_slices
            q[qs] = s.joint_positions
            v[vs] = s.joint_velocities
        else:
            order = self._order
            q[self.q_index] = s.joint_positions[order]
            v[self.v_index] = s.joint_velocities[order]
        self.set_state(q, v)

    @property
    def mass_matrix(self) -> np.ndarray:
        """(nv, nv) symmetric mass matrix."""
        m = np.array(self.data.M)  # pinocchio fills the upper triangle
        np.copyto(m, m.T, where=self._lower)  # the lower triangle from the upper one
        return m

    @property
    def bias(self) -> np.ndarray:
        """(nv,) nonlinear effects (Coriolis, centrifugal and gravity)."""
        return np.asarray(self.data.nle).copy()

    def frame_pose(self, fid: int) -> np.ndarray:
        """(4, 4) world pose of frame ``fid``."""
        return np.asarray(self.data.oMf[fid].homogeneous)

    def frame_jacobian(self, fid: int) -> np.ndarray:
        """(6, nv) world-aligned Jacobian of frame ``fid`` ([linear; angular])."""
        return np.asarray(pin.getFrameJacobian(self.model, self.data, fid,
                                               pin.ReferenceFrame.LOCAL_WORLD_ALIGNED))

    def frame_velocity(self, fid: int) -> np.ndarray:
        """(6,) world-aligned velocity of frame ``fid`` ([linear; angular])."""
        return np.asarray(pin.getFrameVelocity(self.model, self.data, fid,
                                               pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).vector)

    def frame_jdot_v(self, fid: int) -> np.ndarray:
        """(6,) ``Jdot v`` of frame ``fid``: its classical acceleration at zero qdd."""
        return np.asarray(pin.getFrameClassicalAcceleration(
            self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).vector)

    @property
    def com(self) -> np.ndarray:
        """(3,) CoM position, world."""
        return np.asarray(self.data.com[0]).copy()

    @property
    def com_velocity(self) -> np.ndarray:
        """(3,) CoM velocity, world."""
        return np.asarray(self.data.vcom[0]).copy()

    @property
    def com_jacobian(self) -> np.ndarray:
        """(3, nv) CoM Jacobian, world."""
        return np.asarray(self.data.Jcom).copy()

    @property
    def com_jdot_v(self) -> np.ndarray:
        """(3,) CoM acceleration at zero qdd."""
        return np.asarray(self.data.acom[0]).copy()

    def angular_momentum_about(self, point: np.ndarray) -> np.ndarray:
        """(3,) whole-body angular momentum about a world point, kg m^2/s.

        From the centroidal momentum ``data.hg`` that :meth:`set_state`'s
        ``computeAllTerms`` already filled (the same numbers as a separate
        ``computeCentroidalMomentum``, tests/controller_client/test_osc.py).
        """
        hg = self.data.hg
        l_com = np.asarray(hg.angular)
        p = np.asarray(hg.linear)  # m * vcom
        return l_com + np.cross(self.com - np.asarray(point), p)


def yaw_rotation(yaw: float) -> np.ndarray:
    """(3, 3) rotation about z by ``yaw`` rad."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class OscReference:
    """What the walking controller asks the OSC to track this tick.

    Parameters
    ----------
    stance_side : {"left", "right"}
    double_stance : bool
        Both feet in contact (no swing tasks).
    stance_foot : (3,) array
        Stance contact point (the foot frame origin), world.
    com_height_m : float
        H of the CoM plane ``z = H + k_x x + k_y y`` in the stance frame.
    plane_kx, plane_ky : float
        Slopes of the least-inclined plane through the stance foot and the
        next footstep (paper section "Center of Mass Reference").
    yaw_rad : float
        Yaw of the stance/yaw frame.
    yaw_rate_radps : float
        Commanded pelvis yaw rate.
    swing : SwingTrajectory or None
    swing_time_s : float
        Time since the swing started.
    stance_ankle_torque_nm : float
        The MPFC's ankle torque u (acts on L_y); applied as ``-u`` at the ankle joint.
    heading_rad : float
        Commanded pelvis heading (the integral of the yaw-rate command).
    com_xy_target : (2,) array or None
        Horizontal CoM target (world), tracked only when given (standing).
    ds_new_side : {"left", "right"} or None
        In double stance, the foot taking over the load...
    ds_alpha : float
        ...and the share of the vertical load it should carry now (0..1).
    ds_next_foot : (3,) array or None
        In double stance, the new stance contact point (the virtual CoP of
        the ALIP CoM task moves to it linearly with ``ds_alpha``).
    swing_pitch_rad : float or None
        Swing-foot pitch target in the yaw frame (positive: toe down); None
        uses ``-atan(plane_kx)`` (the CoM plane's slope, the authors' rule).
    com_height_target_m : float or None
        The CoM-height task's target above the plane when it differs from
        ``com_height_m`` (the ALIP's H, which the CoM acceleration task keeps):
        the walker's blend after a stance switch. None: ``com_height_m``.
    knee_floor_rad : float or None
        When set, a knee flexed less than this gets the one-sided
        ``OscConfig.knee_floor`` task (both legs, every phase). None: off.
    com_height_weight_scale : float
        Factor on the CoM-height task's weight (``OscConfig.com_z``) this tick
        (the walker raises it over steps down, ``WalkerConfig.step_down_com_weight_gain``).
    """

    stance_side: str
    double_stance: bool
    stance_foot: np.ndarray
    com_height_m: float
    plane_kx: float = 0.0
    plane_ky: float = 0.0
    yaw_rad: float = 0.0
    yaw_rate_radps: float = 0.0
    swing: SwingTrajectory | None = None
    swing_time_s: float = 0.0
    stance_ankle_torque_nm: float = 0.0
    heading_rad: float = 0.0
    com_xy_target: np.ndarray | None = None
    ds_new_side: str | None = None
    ds_alpha: float = 0.0
    ds_next_foot: np.ndarray | None = None
    swing_pitch_rad: float | None = None
    com_height_target_m: float | None = None
    com_height_weight_scale: float = 1.0
    knee_floor_rad: float | None = None


class BipedOsc:
    """The walking OSC of the project's biped: references -> joint torques.

    Parameters
    ----------
    urdf_xml : str
    joint_names : sequence of str
        ``sim.biped.JOINT_NAMES`` order: per side ``hip_roll, hip_yaw,
        hip_pitch, knee, ankle_pitch``.
    torque_limits_nm : mapping joint -> N m
    config : OscConfig
    pelvis_frame : str
    foot_frames, toe_frames, heel_frames : mapping side -> frame name
    sole_half_length_m, sole_half_width_m : float
        When both are > 0 each stance foot is one flat-sole wrench contact
        at its foot frame (CoP inside the sole); otherwise toe and heel
        point contacts (the authors' model of Cassie's line foot).
    """

    def __init__(self, urdf_xml: str, joint_names: Sequence[str],
                 torque_limits_nm: Mapping[str, float], config: OscConfig | None = None,
                 pelvis_frame: str = "pelvis",
                 foot_frames: Mapping[str, str] | None = None,
                 toe_frames: Mapping[str, str] | None = None,
                 heel_frames: Mapping[str, str] | None = None,
                 sole_half_length_m: float = 0.0, sole_half_width_m: float = 0.0) -> None:
        self.config = config or OscConfig()
        self.wbm = WholeBodyModel(urdf_xml, joint_names, floating_base=True)
        self.joint_names = tuple(joint_names)
        sides = ("left", "right")
        foot_frames = foot_frames or {s: f"{s}_foot" for s in sides}
        toe_frames = toe_frames or {s: f"{s}_toe" for s in sides}
        heel_frames = heel_frames or {s: f"{s}_heel" for s in sides}
        w = self.wbm
        self.f_pelvis = w.frame_id(pelvis_frame)
        self.f_foot = {s: w.frame_id(foot_frames[s]) for s in sides}
        self.f_points = {s: (w.frame_id(toe_frames[s]), w.frame_id(heel_frames[s]))
                         for s in sides}
        check_nonnegative("BipedOsc", "sole_half_width_m", sole_half_width_m)
        check_nonnegative("BipedOsc", "sole_half_length_m", sole_half_length_m)
        # A flat sole of non-zero width cannot roll about the toe-heel line in the
        # simulator; toe and heel points alone would leave that roll free in the QP.
        self.flat_foot = sole_half_width_m > 0 and sole_half_length_m > 0
        self.sole_half = (sole_half_length_m, sole_half_width_m)
        self.jidx = {n: i for i, n in enumerate(self.joint_names)}
        for s in sides:
            for j in ("hip_yaw", "ankle_pitch"):
                if f"{s}_{j}" not in self.jidx:
                    raise RobotError(f"joint {s}_{j} missing from joint_names")
        self.tau_max = np.array([torque_limits_nm[n] for n in self.joint_names])
        self.qp = OscQP(w.nv, w.v_index, self.tau_max, self.config, floating_base=True)
        self._w_alip = np.full(2, self.config.alip_com_weight)  # shared by every tick's task
        self._w_alip.setflags(write=False)
        self._point_names = {s: (f"{s}_toe", f"{s}_heel") for s in sides}
        self._yaw_cache: tuple[float, np.ndarray] = (math.nan, _EYE3)

    def _joint_task(self, name: str, gains: TaskGains, q_des: float) -> TaskTerm:
        i = self.jidx[name]
        jac = np.zeros((1, self.wbm.nv))
        jac[0, self.wbm.v_index[i]] = 1.0
        q = self.wbm.q[self.wbm.q_index[i]]
        qd = self.wbm.v[self.wbm.v_index[i]]
        return TaskTerm(name, jac, np.zeros(1), gains.accel1(q_des - q, -qd), gains.w)

    def tasks_and_contacts(self, ref: OscReference
                           ) -> tuple[list[TaskTerm], list[ContactTerm]]:
        """The task and contact terms for ``ref`` at the model's current state."""
        cfg, w = self.config, self.wbm
        # np.dot: the same BLAS calls as ``@`` on these small operands (the walks are
        # bit-identical), with less of matmul's per-call overhead.
        dot = np.dot
        yaw, cached = ref.yaw_rad, self._yaw_cache[0]
        # the walker's yaw changes at stance switches (the sign test tells 0.0 from -0.0)
        if yaw != cached or math.copysign(1.0, yaw) != math.copysign(1.0, cached):
            self._yaw_cache = (yaw, yaw_rotation(yaw))
        r_y = self._yaw_cache[1]
        r_yt = r_y.T
        # Each read once (the properties copy out of pinocchio's data).
        com, vcom, jcom, acom = w.com, w.com_velocity, w.com_jacobian, w.com_jdot_v
        tasks: list[TaskTerm] = []
        # CoM height on the plane: y = z - kx x_s - ky y_s (stance-frame coordinates) -> H.
        c_dir = dot(r_y, np.array([-ref.plane_kx, -ref.plane_ky, 1.0]))
        rel = com - ref.stance_foot
        y = float(dot(c_dir, rel))
        yd = float(dot(c_dir, vcom))
        jc = dot(c_dir, jcom)
        h_des = ref.com_height_m if ref.com_height_target_m is None else ref.com_height_target_m
        acc = cfg.com_z.accel1(h_des - y, -yd)
        tasks.append(TaskTerm("com_z", jc[None, :], np.array([dot(c_dir, acom)]), acc,
                              cfg.com_z.w * ref.com_height_weight_scale))
        if ref.com_xy_target is None and cfg.alip_com_weight > 0 and (
                not ref.double_stance or ref.ds_next_foot is not None):
            # ALIP horizontal CoM acceleration about the stance point; in double stance
            # about the virtual CoP moving linearly to the new foot (paper eq. cop_input).
            p = np.asarray(ref.stance_foot, dtype=np.float64)
            if ref.double_stance and ref.ds_next_foot is not None:
                a = min(1.0, max(0.0, float(ref.ds_alpha)))
                p = (1 - a) * p + a * np.asarray(ref.ds_next_foot, dtype=np.float64)
            g = 9.81
            k = g / ref.com_height_m
            c0, c1, _ = dot(r_yt, com - p).tolist()
            a0, a1 = k * c0, k * c1
            if not ref.double_stance:
                a0 += ref.stance_ankle_torque_nm / (w.total_mass_kg * ref.com_height_m)
            acc = dot(r_y, np.array([a0, a1, 0.0]))[:2]
            tasks.append(TaskTerm("com_xy_alip", jcom[:2], acom[:2], acc, self._w_alip))
        if ref.com_xy_target is not None:
            acc = cfg.com_xy.accel(np.asarray(ref.com_xy_target) - com[:2], -vcom[:2])
            tasks.append(TaskTerm("com_xy", jcom[:2], acom[:2], acc, cfg.com_xy.w))
        # Pelvis roll and pitch to zero in the yaw frame; yaw rate.
        r_p = w.frame_pose(self.f_pelvis)[:3, :3]
        err = pin.log3(dot(r_y, r_p.T))  # world-frame rotation vector taking R_p to R_des
        err_y = dot(r_yt, err)
        jp = w.frame_jacobian(self.f_pelvis)[3:]
        om = w.frame_velocity(self.f_pelvis)[3:]
        jdv = w.frame_jdot_v(self.f_pelvis)[3:]
        jp_y = dot(r_yt, jp)
        om_y = dot(r_yt, om)
        jdv_y = dot(r_yt, jdv)
        e0, e1, _ = err_y.tolist()
        o0, o1, _ = om_y.tolist()
        acc = cfg.pelvis_roll_pitch.accel_seq((e0, e1), (-o0, -o1))
        tasks.append(TaskTerm("pelvis_roll_pitch", jp_y[:2], jdv_y[:2], acc,
                              cfg.pelvis_roll_pitch.w))
        yaw_p = math.atan2(r_p[1, 0], r_p[0, 0])
        yaw_err = math.remainder(ref.heading_rad - yaw_p, 2 * math.pi)
        acc = cfg.pelvis_yaw_rate.accel1(yaw_err, ref.yaw_rate_radps - om[2])
        tasks.append(TaskTerm("pelvis_yaw_rate", jp[2:3], jdv[2:3], acc,
                              cfg.pelvis_yaw_rate.w))
        stance = ref.stance_side
        swing_side = "right" if stance == "left" else "left"
        active = _SIDES if ref.double_stance else (stance,)
        contacts = []
        for s in active:
            if self.flat_foot:
                fid = self.f_foot[s]
                contacts.append(ContactTerm(f"{s}_sole", w.frame_jacobian(fid),
                                            w.frame_jdot_v(fid), self.sole_half[0],
                                            self.sole_half[1], w.frame_pose(fid)[:3, :3]))
                continue
            for k, fid in enumerate(self.f_points[s]):
                jac = w.frame_jacobian(fid)[:3]
                contacts.append(ContactTerm(self._point_names[s][k], jac,
                                            w.frame_jdot_v(fid)[:3]))
        if not ref.double_stance and ref.swing is not None:
            fid = self.f_foot[swing_side]
            p_des, v_des, a_des = ref.swing.evaluate(ref.swing_time_s)
            pose = w.frame_pose(fid)
            jf = w.frame_jacobian(fid)
            vf = w.frame_velocity(fid)
            jdv_f = w.frame_jdot_v(fid)
            acc_w = dot(r_y, cfg.swing_foot.accel_seq(dot(r_yt, p_des - pose[:3, 3]).tolist(),
                                                      dot(r_yt, v_des - vf[:3]).tolist(),
                                                      dot(r_yt, a_des).tolist()))
            tasks.append(TaskTerm("swing_foot", dot(r_yt, jf[:3]), dot(r_yt, jdv_f[:3]),
                                  dot(r_yt, acc_w), cfg.swing_foot.w))
            # Swing toe: foot pitch (in the yaw frame) to -atan(k_x) (toe up when stepping up).
            rf = pose[:3, :3]
            xf = dot(r_yt, rf[:, 0])
            pitch = math.atan2(-xf[2], math.hypot(xf[0], xf[1]))
            pitch_des = (-math.atan(ref.plane_kx) if ref.swing_pitch_rad is None
                         else float(ref.swing_pitch_rad))
            jang = dot(r_yt, jf[3:])[1:2]
            om_f = dot(r_yt, vf[3:])[1]
            acc = cfg.swing_toe.accel1(pitch_des - pitch, -om_f)
            tasks.append(TaskTerm("swing_toe", jang, dot(r_yt, jdv_f[3:])[1:2], acc,
                                  cfg.swing_toe.w))
            tasks.append(self._joint_task(f"{swing_side}_hip_yaw", cfg.hip_yaw, 0.0))
        if ref.knee_floor_rad is not None:
            floor = float(ref.knee_floor_rad)
            for s in _SIDES:
                name = f"{s}_knee"
                if self.wbm.q[self.wbm.q_index[self.jidx[name]]] < floor:
                    tasks.append(self._joint_task(name, cfg.knee_floor, floor))
        return tasks, contacts

    def compute(self, sample: RobotSample, ref: OscReference) -> OscResult:
        """Joint torques (``joint_names`` order) for one control tick."""
        self.wbm.set_from_sample(sample)
        tasks, contacts = self.tasks_and_contacts(ref)
        return self.solve_terms(ref, tasks, contacts)

    def solve_terms(self, ref: OscReference, tasks: Sequence[TaskTerm],
                    contacts: Sequence[ContactTerm]) -> OscResult:
        """Solve the QP for terms built by :meth:`tasks_and_contacts` at the current state."""
        limits = self.tau_max.copy()
        target: dict[int, float] = {}
        i_ank = self.jidx[f"{ref.stance_side}_ankle_pitch"]
        lim = self.config.stance_ankle_torque_limit_nm
        if not ref.double_stance:
            limits[i_ank] = min(limits[i_ank], lim)
            # ALIP: L_y' = m g x + u, and the ground moment on the robot is minus the
            # ankle joint torque on the (fixed) foot, so tau_ankle = -u.
            target[i_ank] = min(lim, max(-lim, -float(ref.stance_ankle_torque_nm)))
        split = None
        if ref.double_stance and ref.ds_new_side is not None:
            idx = [k for k, c in enumerate(contacts) if c.name.startswith(ref.ds_new_side)]
            split = (idx, min(1.0, max(0.0, float(ref.ds_alpha))))
        return self.qp.solve(self.wbm.mass_matrix, self.wbm.bias, contacts, tasks, target,
                             limits, split)
