"""Swing-foot reference: a minimum-snap spline through start, a raised waypoint and the target.

Acosta & Posa 2023, section "Swing Foot Reference": a waypoint ``w1`` above
the line joining the swing foot's start ``w0`` and the latest MPFC footstep
``w2``, then a minimum-snap spline through ``w0, w1, w2``. ANCHOR_FACTS
(authors' code): waypoints at path fractions 0, 0.5 and 1; the mid waypoint
raised 0.14 m (simulation) along the normal of the step in the vertical
plane, plus 0.4 h when stepping up and 0.2 h when stepping down by ``h``
(|h| >= 2.5 cm); zero start velocity; a downward end velocity.

The spline is two degree-7 polynomial segments per axis, of equal duration
``T/2``. Minimising the integral of the squared snap subject to position,
velocity and acceleration at both ends, the mid position, and continuity of
derivatives 0..6 at the mid point is an equality-constrained QP whose KKT
system is solved in closed form (16 coefficients per axis).

Examples
--------
>>> import numpy as np
>>> cfg = SwingConfig(target_offset_z_m=0.0)
>>> traj = SwingTrajectory.plan(np.zeros(3), np.array([0.3, 0.0, 0.0]), 0.32, cfg)
>>> p, v, a = traj.evaluate(0.16)
>>> round(float(p[2]), 3), round(float(p[0]), 3)
(0.14, 0.15)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from foothold_api.config import check_nonnegative, check_positive
from foothold_api.errors import ConfigError

__all__ = ["SwingConfig", "SwingTrajectory", "min_snap_two_segments"]

_DEG = 7
_NC = _DEG + 1


@dataclass(frozen=True)
class SwingConfig:
    """Swing-foot trajectory settings.

    Parameters
    ----------
    apex_height_m : float
        Mid-waypoint raise along the step's vertical-plane normal (0.14 m,
        authors' simulation value, ANCHOR_FACTS).
    step_up_gain, step_down_gain : float
        Extra raise as a fraction of the step height when stepping up / down
        (0.4 and 0.2, ANCHOR_FACTS).
    step_height_threshold_m : float
        |h| below which no extra raise is added (2.5 cm, ANCHOR_FACTS).
    end_velocity_z_mps : float
        Vertical velocity at the end of swing (negative: downward). -0.2 m/s:
        faster impacts cost the lateral ALIP momentum a few per cent per step
        (measured), slower ones made touchdowns late.
    target_offset_z_m : float
        Offset added to the target height (negative aims slightly into the
        ground so touchdown happens on time on rigid contact).
    mid_fraction : float
        Where along the start-target segment the raised mid waypoint lies
        (0.5 in the authors' code, ANCHOR_FACTS); larger moves the foot
        forward earlier in the swing.
    step_up_mid_fraction : float
        ``mid_fraction`` when stepping up (``h >= step_height_threshold_m``):
        smaller lifts the foot before it moves forward, so a toe standing
        close to a riser clears its nosing (0.2: with 0.5 the toe of a foot
        11 cm before a 15 cm riser hit the nosing in every stairs run; with
        0.2 the spline first moves the foot back ~3 cm while lifting it, and
        the step up landed on the tread).
    step_up_mid_time_fraction : float
        When the spline passes the raised waypoint of a step up without a
        known edge, as a fraction of the swing (0.5: equal segments).
    edge_clearance_m : float
        Step up with a known edge (the nosing where the swing path enters the
        target foothold, :meth:`SwingTrajectory.plan`): the mid waypoint puts
        the sole this far above the nosing...
    step_down_edge_clearance_m : float or None
        ``edge_clearance_m`` for a step down over a known nosing (the one the
        swing foot leaves); None: the same. 0.08 m: with 0.05 m and the
        sagittal ALIP residual fed forward (``WalkerConfig.alip_residual_gain``)
        the trailing foot, hanging from the pelvis as the CoM came down to its
        lower plane, touched the curb's top again 9 cm in front of where it
        had stood (3 of 10 curb seeds: a fall, a toe over the edge); with
        0.08 m 10/10 (docs/walking.md, fifth round).
    edge_toe_offset_m : float
        ...with the foot frame this far before the nosing along the step
        (the blade's toe half-length 0.09 m plus 3 cm), so the toe is past
        the riser only once it is above the nosing.
    edge_mid_time_bounds : (float, float)
        Bounds on the waypoint's time, as fractions of the swing, when an edge
        is known (see :meth:`SwingTrajectory._plan_over_edge`).
    edge_max_raise_m : float
        With a known edge, the vertical waypoint at most this far above the
        higher of start and target.
    step_end_velocity_z_mps : float or None
        ``end_velocity_z_mps`` for a step up or down (``|h| >=
        step_height_threshold_m``); None: the same as on flat ground.
    """

    apex_height_m: float = 0.14
    step_up_gain: float = 0.4
    step_down_gain: float = 0.2
    step_height_threshold_m: float = 0.025
    end_velocity_z_mps: float = -0.2
    target_offset_z_m: float = -0.01
    mid_fraction: float = 0.5
    step_up_mid_fraction: float = 0.2
    step_up_mid_time_fraction: float = 0.5
    edge_clearance_m: float = 0.05
    step_down_edge_clearance_m: float | None = 0.08
    edge_toe_offset_m: float = 0.12
    edge_mid_time_bounds: tuple[float, float] = (0.25, 0.6)
    edge_max_raise_m: float = 0.25
    step_end_velocity_z_mps: float | None = None

    def __post_init__(self) -> None:
        o = "SwingConfig"
        check_positive(o, "apex_height_m", self.apex_height_m)
        check_nonnegative(o, "step_up_gain", self.step_up_gain)
        check_nonnegative(o, "step_down_gain", self.step_down_gain)
        check_nonnegative(o, "step_height_threshold_m", self.step_height_threshold_m)
        if not math.isfinite(self.end_velocity_z_mps) or self.end_velocity_z_mps > 0:
            raise ConfigError(f"{o}.end_velocity_z_mps must be <= 0 (downward)")
        if not math.isfinite(self.target_offset_z_m) or abs(self.target_offset_z_m) > 0.05:
            raise ConfigError(f"{o}.target_offset_z_m must be within +-0.05 m")
        for name in ("mid_fraction", "step_up_mid_fraction", "step_up_mid_time_fraction"):
            if not 0.1 <= getattr(self, name) <= 0.9:
                raise ConfigError(f"{o}.{name} must be in [0.1, 0.9]")
        check_nonnegative(o, "edge_clearance_m", self.edge_clearance_m)
        if self.step_down_edge_clearance_m is not None:
            check_nonnegative(o, "step_down_edge_clearance_m", self.step_down_edge_clearance_m)
        check_nonnegative(o, "edge_toe_offset_m", self.edge_toe_offset_m)
        check_positive(o, "edge_max_raise_m", self.edge_max_raise_m)
        v = self.step_end_velocity_z_mps
        if v is not None and (not math.isfinite(v) or v > 0):
            raise ConfigError(f"{o}.step_end_velocity_z_mps must be <= 0 (downward) or None")
        lo, hi = self.edge_mid_time_bounds
        if not 0.1 <= lo <= hi <= 0.9:
            raise ConfigError(f"{o}.edge_mid_time_bounds must satisfy 0.1 <= lo <= hi <= 0.9")


#: ``_PVA_FACTOR[d, k] t^_PVA_POWER[d, k]`` is the d-th derivative of ``t^k`` (d = 0, 1, 2).
_PVA_FACTOR = np.array([[float(math.perm(k, d)) if k >= d else 0.0 for k in range(_NC)]
                        for d in range(3)])
_PVA_POWER = np.array([[max(k - d, 0) for k in range(_NC)] for d in range(3)])


def _basis(t: float, d: int) -> np.ndarray:
    """Row r with r @ c = d-th derivative at t of sum c_k t^k (k = 0..7)."""
    out = np.zeros(_NC)
    for k in range(d, _NC):
        out[k] = math.perm(k, d) * t ** (k - d)
    return out


def _snap_cost(t_seg: float) -> np.ndarray:
    """(8, 8) Q with c^T Q c = integral over [0, t_seg] of the squared 4th derivative."""
    q = np.zeros((_NC, _NC))
    for i in range(4, _NC):
        for j in range(4, _NC):
            ci = math.perm(i, 4) * math.perm(j, 4)
            p = i + j - 7
            q[i, j] = ci * t_seg**p / p
    return q


@lru_cache(maxsize=256)
def _kkt_inverse(t_a: float, t_b: float) -> np.ndarray:
    """Inverse of the KKT matrix of the two-segment min-snap problem (segment durations
    ``t_a`` and ``t_b``; it depends only on them)."""
    n = 2 * _NC
    rows = []
    # segment 0 at its start: p, v, a
    for d in range(3):
        r = np.zeros(n)
        r[:_NC] = _basis(0.0, d)
        rows.append(r)
    # segment 0 end position, segment 1 start position (both = w1)
    r = np.zeros(n)
    r[:_NC] = _basis(t_a, 0)
    rows.append(r)
    r = np.zeros(n)
    r[_NC:] = _basis(0.0, 0)
    rows.append(r)
    # continuity of derivatives 1..6 at the junction
    for d in range(1, 7):
        r = np.zeros(n)
        r[:_NC] = _basis(t_a, d)
        r[_NC:] = -_basis(0.0, d)
        rows.append(r)
    # segment 1 at its end: p, v, a
    for d in range(3):
        r = np.zeros(n)
        r[_NC:] = _basis(t_b, d)
        rows.append(r)
    a = np.array(rows)
    q = np.zeros((n, n))
    q[:_NC, :_NC] = _snap_cost(t_a)
    q[_NC:, _NC:] = _snap_cost(t_b)
    m = a.shape[0]
    kkt = np.zeros((n + m, n + m))
    kkt[:n, :n] = 2 * q
    kkt[:n, n:] = a.T
    kkt[n:, :n] = a
    return np.linalg.inv(kkt)


def min_snap_two_segments(w0: np.ndarray, w1: np.ndarray, w2: np.ndarray, duration_s: float,
                          v0: np.ndarray, v2: np.ndarray, mid_time_fraction: float = 0.5
                          ) -> np.ndarray:
    """Coefficients of the minimum-snap spline through ``w0, w1, w2``.

    Parameters
    ----------
    w0, w1, w2 : (d,) arrays
        Waypoints at t = 0, ``mid_time_fraction`` T, T.
    duration_s : float
        T, s (> 0).
    v0, v2 : (d,) arrays
        Velocities at both ends; accelerations at both ends are zero.
    mid_time_fraction : float
        When the spline passes ``w1``, as a fraction of T, in (0, 1) (the
        authors' code: 0.5, two segments of equal duration).

    Returns
    -------
    (2, 8, d) array
        Polynomial coefficients (ascending powers, local time of each segment).
    """
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    if not 0.0 < mid_time_fraction < 1.0:
        raise ValueError(f"mid_time_fraction must be in (0, 1), got {mid_time_fraction}")
    t_a = round(duration_s * mid_time_fraction, 9)
    kinv = _kkt_inverse(t_a, round(duration_s - t_a, 9))
    dim = len(w0)
    n = 2 * _NC
    out = np.zeros((2, _NC, dim))
    for k in range(dim):
        b = np.array([w0[k], v0[k], 0.0, w1[k], w1[k], 0, 0, 0, 0, 0, 0, w2[k], v2[k], 0.0])
        rhs = np.concatenate([np.zeros(n), b])
        c = kinv @ rhs
        out[0, :, k] = c[:_NC]
        out[1, :, k] = c[_NC:n]
    return out


@dataclass(frozen=True)
class SwingTrajectory:
    """A planned swing-foot trajectory in world coordinates.

    Build it with :meth:`plan`; :meth:`evaluate` gives the desired position,
    velocity and acceleration at a time since the start of swing (clamped to
    ``[0, duration_s]``; after the end it holds the target with the end velocity).
    """

    coefficients: np.ndarray  # (2, 8, 3)
    duration_s: float
    start: np.ndarray
    mid: np.ndarray
    target: np.ndarray
    mid_time_s: float | None = None  # when the spline passes ``mid`` (None: duration / 2)

    @staticmethod
    def plan(start: np.ndarray, target: np.ndarray, duration_s: float,
             config: SwingConfig, edge: np.ndarray | None = None) -> SwingTrajectory:
        """Plan from ``start`` (3,) to ``target`` (3,) over ``duration_s``.

        The mid waypoint is the midpoint of the segment raised along the unit
        normal of the step in its vertical plane (pointing up), by
        ``apex_height_m`` plus the step-up / step-down extra.

        ``edge`` (3,), optional: the nosing the swing passes, for a step up
        where the straight swing path enters the target's foothold, for a
        step down where it leaves the start's (its height that face's). For a
        step (``|h| >= step_height_threshold_m``) it replaces the rule above:
        the mid waypoint is the toe's (up) or heel's (down) corner
        ``edge_toe_offset_m`` from the nosing along the step and
        ``edge_clearance_m`` above it (see :meth:`_plan_over_edge`).
        """
        start = np.asarray(start, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64).copy()
        if start.shape != (3,) or target.shape != (3,):
            raise ValueError("start and target must be (3,) arrays")
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(target))):
            raise ValueError("start and target must be finite")
        if edge is not None:
            edge = np.asarray(edge, dtype=np.float64)
            if edge.shape != (3,) or not np.all(np.isfinite(edge)):
                raise ValueError("edge must be a finite (3,) array")
        target[2] += config.target_offset_z_m
        step = target - start
        h = step[2]
        horiz = float(np.hypot(step[0], step[1]))
        up = h >= config.step_height_threshold_m
        down = h <= -config.step_height_threshold_m
        vz_end = (config.step_end_velocity_z_mps
                  if (up or down) and config.step_end_velocity_z_mps is not None
                  else config.end_velocity_z_mps)
        v2 = np.array([0.0, 0.0, vz_end])
        if (up or down) and edge is not None and horiz > 1e-9:
            got = SwingTrajectory._plan_over_edge(start, target, edge, float(duration_s), config,
                                                  v2, up)
            if got is not None:
                return got
        if horiz > 1e-9:
            e = step[:2] / horiz
            normal = np.array([-e[0] * h, -e[1] * h, horiz])
            normal /= np.linalg.norm(normal)
        else:
            normal = np.array([0.0, 0.0, 1.0])
        raise_m = config.apex_height_m
        if up:
            raise_m += config.step_up_gain * h
        elif h <= -config.step_height_threshold_m:
            raise_m += config.step_down_gain * -h
        frac = config.step_up_mid_fraction if up else config.mid_fraction
        tau = config.step_up_mid_time_fraction if up else 0.5
        mid = start + frac * (target - start) + raise_m * normal
        c = min_snap_two_segments(start, mid, target, duration_s, np.zeros(3), v2, tau)
        return SwingTrajectory(coefficients=c, duration_s=float(duration_s), start=start,
                               mid=mid, target=target, mid_time_s=tau * float(duration_s))

    @staticmethod
    def _plan_over_edge(start: np.ndarray, target: np.ndarray, edge: np.ndarray,
                        duration_s: float, config: SwingConfig, v2: np.ndarray, up: bool
                        ) -> SwingTrajectory | None:
        """Step up or down over a known nosing (see :meth:`plan`); None when it is not
        between start and target.

        Up: the waypoint is the corner the toe must clear, ``edge_toe_offset_m``
        before the nosing along the step (behind the start when the toe starts
        closer than that, so it lifts before it moves on). Down: the corner the
        heel must clear, ``edge_toe_offset_m`` past the nosing the foot leaves
        (not past the target). Either way ``edge_clearance_m`` above the
        higher of nosing and start (``step_down_edge_clearance_m`` down, when
        set). The two segments'
        durations split the swing so that their accelerations, about
        proportional to length / duration^2, are equal:
        ``tau = sqrt(L1) / (sqrt(L1) + sqrt(L2))``, clipped to
        ``edge_mid_time_bounds``.
        """
        step_xy = target[:2] - start[:2]
        horiz = float(np.hypot(*step_xy))
        e = step_xy / horiz
        s_n = float((edge[:2] - start[:2]) @ e)
        if not 0.0 < s_n < horiz:
            return None
        mid = np.empty(3)
        s_w = (s_n - config.edge_toe_offset_m if up
               else min(s_n + config.edge_toe_offset_m, horiz))
        mid[:2] = start[:2] + s_w * e
        clearance = (config.edge_clearance_m if up or config.step_down_edge_clearance_m is None
                     else config.step_down_edge_clearance_m)
        mid[2] = min(max(float(edge[2]), float(start[2])) + clearance,
                     max(float(start[2]), float(target[2])) + config.edge_max_raise_m)
        l1 = math.sqrt(float(np.linalg.norm(mid - start)))
        l2 = math.sqrt(float(np.linalg.norm(target - mid)))
        lo, hi = config.edge_mid_time_bounds
        tau = min(hi, max(lo, l1 / max(l1 + l2, 1e-9)))
        c = min_snap_two_segments(start, mid, target, duration_s, np.zeros(3), v2, tau)
        return SwingTrajectory(coefficients=c, duration_s=duration_s, start=start, mid=mid,
                               target=target, mid_time_s=tau * duration_s)

    def evaluate(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (m), velocity (m/s), acceleration (m/s^2) at ``t_s`` since swing start."""
        t_seg = self.duration_s / 2 if self.mid_time_s is None else self.mid_time_s
        t = min(max(t_s, 0.0), self.duration_s)
        pva = self._pva(t, t_seg)
        a = np.zeros(3) if t_s > self.duration_s else pva[2]
        return pva[0], pva[1], a

    def _pva(self, t: float, t_seg: float) -> np.ndarray:
        """(3, 3) rows position, velocity, acceleration at ``t`` with the junction at ``t_seg``."""
        seg = 0 if t < t_seg else 1
        tl = t - seg * t_seg
        pw = np.cumprod(np.full(_NC, tl))  # t^1 .. t^8
        pw = np.concatenate(([1.0], pw[:-1]))  # t^0 .. t^7
        return (_PVA_FACTOR * pw[_PVA_POWER]) @ self.coefficients[seg]  # type: ignore[no-any-return]
