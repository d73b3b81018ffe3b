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
    """

    apex_height_m: float = 0.14
    step_up_gain: float = 0.4
    step_down_gain: float = 0.2
    step_height_threshold_m: float = 0.025
    end_velocity_z_mps: float = -0.2
    target_offset_z_m: float = -0.01
    mid_fraction: float = 0.5
    step_up_mid_fraction: float = 0.2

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
        for name in ("mid_fraction", "step_up_mid_fraction"):
            if not 0.1 <= getattr(self, name) <= 0.9:
                raise ConfigError(f"{o}.{name} must be in [0.1, 0.9]")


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


@lru_cache(maxsize=64)
def _kkt_inverse(t_seg: float) -> np.ndarray:
    """Inverse of the KKT matrix of the two-segment min-snap problem (depends only on time)."""
    n = 2 * _NC
    rows = []
    # segment 0 at its start: p, v, a
    for d in range(3):
        r = np.zeros(n)
        r[:_NC] = _basis(0.0, d)
        rows.append(r)
    # segment 0 end position, segment 1 start position (both = w1)
    r = np.zeros(n)
    r[:_NC] = _basis(t_seg, 0)
    rows.append(r)
    r = np.zeros(n)
    r[_NC:] = _basis(0.0, 0)
    rows.append(r)
    # continuity of derivatives 1..6 at the junction
    for d in range(1, 7):
        r = np.zeros(n)
        r[:_NC] = _basis(t_seg, d)
        r[_NC:] = -_basis(0.0, d)
        rows.append(r)
    # segment 1 at its end: p, v, a
    for d in range(3):
        r = np.zeros(n)
        r[_NC:] = _basis(t_seg, d)
        rows.append(r)
    a = np.array(rows)
    q = np.zeros((n, n))
    q[:_NC, :_NC] = _snap_cost(t_seg)
    q[_NC:, _NC:] = _snap_cost(t_seg)
    m = a.shape[0]
    kkt = np.zeros((n + m, n + m))
    kkt[:n, :n] = 2 * q
    kkt[:n, n:] = a.T
    kkt[n:, :n] = a
    return np.linalg.inv(kkt)


def min_snap_two_segments(w0: np.ndarray, w1: np.ndarray, w2: np.ndarray, duration_s: float,
                          v0: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """Coefficients of the minimum-snap spline through ``w0, w1, w2``.

    Parameters
    ----------
    w0, w1, w2 : (d,) arrays
        Waypoints at t = 0, T/2, T.
    duration_s : float
        T, s (> 0).
    v0, v2 : (d,) arrays
        Velocities at both ends; accelerations at both ends are zero.

    Returns
    -------
    (2, 8, d) array
        Polynomial coefficients (ascending powers, local time of each segment).
    """
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    t_seg = duration_s / 2
    kinv = _kkt_inverse(round(t_seg, 9))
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

    @staticmethod
    def plan(start: np.ndarray, target: np.ndarray, duration_s: float,
             config: SwingConfig) -> SwingTrajectory:
        """Plan from ``start`` (3,) to ``target`` (3,) over ``duration_s``.

        The mid waypoint is the midpoint of the segment raised along the unit
        normal of the step in its vertical plane (pointing up), by
        ``apex_height_m`` plus the step-up / step-down extra.
        """
        start = np.asarray(start, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64).copy()
        if start.shape != (3,) or target.shape != (3,):
            raise ValueError("start and target must be (3,) arrays")
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(target))):
            raise ValueError("start and target must be finite")
        target[2] += config.target_offset_z_m
        step = target - start
        h = step[2]
        horiz = float(np.hypot(step[0], step[1]))
        if horiz > 1e-9:
            e = step[:2] / horiz
            normal = np.array([-e[0] * h, -e[1] * h, horiz])
            normal /= np.linalg.norm(normal)
        else:
            normal = np.array([0.0, 0.0, 1.0])
        raise_m = config.apex_height_m
        if h >= config.step_height_threshold_m:
            raise_m += config.step_up_gain * h
        elif h <= -config.step_height_threshold_m:
            raise_m += config.step_down_gain * -h
        frac = (config.step_up_mid_fraction if h >= config.step_height_threshold_m
                else config.mid_fraction)
        mid = start + frac * (target - start) + raise_m * normal
        v2 = np.array([0.0, 0.0, config.end_velocity_z_mps])
        c = min_snap_two_segments(start, mid, target, duration_s, np.zeros(3), v2)
        return SwingTrajectory(coefficients=c, duration_s=float(duration_s), start=start,
                               mid=mid, target=target)

    def evaluate(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (m), velocity (m/s), acceleration (m/s^2) at ``t_s`` since swing start."""
        t_seg = self.duration_s / 2
        t = min(max(t_s, 0.0), self.duration_s)
        seg = 0 if t < t_seg else 1
        tl = t - seg * t_seg
        pw = np.cumprod(np.full(_NC, tl))  # t^1 .. t^8
        pw = np.concatenate(([1.0], pw[:-1]))  # t^0 .. t^7
        pva = (_PVA_FACTOR * pw[_PVA_POWER]) @ self.coefficients[seg]  # rows p, v, a
        a = np.zeros(3) if t_s > self.duration_s else pva[2]
        return pva[0], pva[1], a
