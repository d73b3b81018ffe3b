"""Scripted walking without a controller, with a drifting state estimate.

For recordings that need no controller: the pelvis moves along a straight
path at a commanded speed with step-periodic bobbing and sway; stance feet
alternate and are placed flat on the true terrain surface (searching along
the path for a spot where the whole blade foot lies on one steppable face,
so stepping stones and stairs work); the swing foot follows a smooth arc.
The state estimate drifts like Cassie's (the paper, Sec. on drift
correction: "a consistent upward drift due to impacts during touchdown"):
an upward z jump at each touchdown plus a slow random walk. Each time step
yields both the true and the estimated :class:`foothold_api.RobotState`.

Timing (``T = t_ss_s + t_ds_s``): step ``k >= 1`` touches down at ``k T``;
``[k T, k T + t_ds_s)`` is double support and ``[k T + t_ds_s, (k + 1) T)``
single support on the foot that touched down at ``k T`` while the other
swings. At ``t = 0`` both feet stand beside the start point, the left one
is the stance foot and the right one swings first. ANCHOR_FACTS gives the
authors' simulation timing: T_ss 0.32 s, T_ds 0.10 s, stance width 0.30 m.

Frames: the true poses are in the simulator's ``world`` frame (the terrain's
frame); the estimate is in ``odom`` = world shifted by the drift vector.

Examples
--------
>>> import numpy as np
>>> from sim.terrain import make_terrain
>>> walk = ScriptedWalk(make_terrain("stairs", tread_m=0.5), WalkConfig(speed_mps=0.4),
...                     rng=np.random.default_rng(0))
>>> samples = list(walk.samples(duration_s=1.0))
>>> len(samples), samples[-1].true_state.stance
(100, 'left')
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from foothold_api.config import check_nonnegative, check_positive
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold, Header, RobotState, StanceSide
from sim.terrain import Terrain, TerrainError

__all__ = ["WalkConfig", "Footstep", "TrajectorySample", "ScriptedWalk", "sensor_poses"]

log = logging.getLogger(__name__)

#: Phase boundaries (touchdown, end of double support) are resolved with this tolerance,
#: so sample times that hit a boundary up to rounding fall on its later side.
_TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class WalkConfig:
    """Parameters of a scripted walk (SI units).

    Parameters
    ----------
    speed_mps : float
        Commanded forward speed along the path.
    heading_rad : float
        Direction of the straight path (yaw of the pelvis and feet).
    start_xy_m : (2,) floats
        Pelvis start point; the path is ``start + s (cos h, sin h)``.
    t_ss_s, t_ds_s : float
        Single- and double-support durations (authors' simulation: 0.32 s,
        0.10 s; ANCHOR_FACTS).
    stance_width_m : float
        Lateral distance between the feet (authors' simulation: 0.30 m).
    base_height_m : float
        Pelvis-frame height above the stance-foot reference height (the
        project biped's nominal crouch: about 1.04 m).
    bob_amplitude_m, sway_amplitude_m : float
        Vertical bobbing (lowest at touchdown, period T) and lateral sway
        towards the stance foot (period 2 T).
    swing_height_m : float
        Swing-foot apex above the straight line between lift-off and
        touchdown, plus half of any height change.
    foot_length_m, foot_width_m : float
        Blade foot size used to find placements fully on one face.
    edge_margin_m : float
        Placements keep the foot this far inside the face.
    placement_search_m : float
        Largest shift along the path from the nominal footstep.
    touchdown_jump_m : float
        Upward z jump of the estimate at each touchdown (the paper reports
        the upward drift but no size: 5 mm is this project's choice).
    drift_sigma_xy_m_per_sqrt_s, drift_sigma_z_m_per_sqrt_s : float
        Random-walk intensity of the estimate's drift.
    time_step_s : float
        Sample period (100 Hz, the RobotState rate of ARCHITECTURE.md).
    """

    speed_mps: float = 0.4
    heading_rad: float = 0.0
    start_xy_m: tuple[float, float] = (0.0, 0.0)
    t_ss_s: float = 0.32
    t_ds_s: float = 0.10
    stance_width_m: float = 0.30
    base_height_m: float = 1.04
    bob_amplitude_m: float = 0.015
    sway_amplitude_m: float = 0.03
    swing_height_m: float = 0.10
    foot_length_m: float = 0.18
    foot_width_m: float = 0.04
    edge_margin_m: float = 0.02
    placement_search_m: float = 0.3
    touchdown_jump_m: float = 0.005
    drift_sigma_xy_m_per_sqrt_s: float = 0.002
    drift_sigma_z_m_per_sqrt_s: float = 0.001
    time_step_s: float = 0.01

    def __post_init__(self) -> None:
        o = "WalkConfig"
        check_nonnegative(o, "speed_mps", self.speed_mps)
        for name in ("t_ss_s", "stance_width_m", "base_height_m", "foot_length_m",
                     "foot_width_m", "time_step_s"):
            check_positive(o, name, getattr(self, name))
        for name in ("t_ds_s", "bob_amplitude_m", "sway_amplitude_m", "swing_height_m",
                     "edge_margin_m", "placement_search_m", "touchdown_jump_m",
                     "drift_sigma_xy_m_per_sqrt_s", "drift_sigma_z_m_per_sqrt_s"):
            check_nonnegative(o, name, getattr(self, name))
        if not math.isfinite(self.heading_rad):
            raise ConfigError(f"{o}.heading_rad must be finite")
        if len(self.start_xy_m) != 2 or not all(math.isfinite(v) for v in self.start_xy_m):
            raise ConfigError(f"{o}.start_xy_m must be two finite numbers")

    @property
    def step_period_s(self) -> float:
        """``T = t_ss_s + t_ds_s``."""
        return self.t_ss_s + self.t_ds_s


@dataclass(frozen=True)
class Footstep:
    """A planned foot placement.

    ``index`` 0 and -1 are the initial left and right feet; step ``k >= 1``
    touches down at ``touchdown_s = k T``. ``pose`` is ``T_world_foot``
    (flat on face ``face_id``), ``shift_m`` the shift along the path from
    the nominal placement.
    """

    index: int
    side: StanceSide
    touchdown_s: float
    pose: np.ndarray
    face_id: int
    shift_m: float


@dataclass(frozen=True, eq=False)
class TrajectorySample:
    """One time step of a scripted walk.

    Attributes
    ----------
    index : int
    t_s : float
    stamp_ns : int
        ``round(t_s * 1e9)``.
    true_state : RobotState
        In the ``world`` frame (header frame id ``"world"``).
    estimated_state : RobotState
        In ``odom`` (frame id ``"odom"``): the true poses shifted by ``drift_m``.
    drift_m : (3,) array
        ``p_odom - p_world`` of every estimated position.
    step_index : int
        Number of touchdowns so far.
    touchdown : bool
        Whether a touchdown happened in ``(t_s - time_step_s, t_s]``.
    """

    index: int
    t_s: float
    stamp_ns: int
    true_state: RobotState
    estimated_state: RobotState
    drift_m: np.ndarray
    step_index: int
    touchdown: bool


def sensor_poses(sample: TrajectorySample, T_base_sensor: npt.ArrayLike
                 ) -> tuple[np.ndarray, np.ndarray]:
    """True ``T_world_sensor`` and estimated ``T_odom_sensor`` of a sensor fixed to the pelvis
    (for the project's biped: ``BipedModel.T_base_camera``)."""
    Tbs = np.asarray(T_base_sensor, dtype=np.float64)
    return (sample.true_state.base_pose @ Tbs, sample.estimated_state.base_pose @ Tbs)


def _interpolate_rotation(Ra: np.ndarray, Rb: np.ndarray, e: float) -> np.ndarray:
    """Geodesic interpolation ``Ra exp(e log(Ra^T Rb))`` (angles below pi)."""
    Rd = Ra.T @ Rb
    cos_t = min(1.0, max(-1.0, 0.5 * (np.trace(Rd) - 1.0)))
    theta = math.acos(cos_t)
    if theta < 1e-12:
        return Ra.copy()
    w = np.array([Rd[2, 1] - Rd[1, 2], Rd[0, 2] - Rd[2, 0], Rd[1, 0] - Rd[0, 1]])
    axis = w / np.linalg.norm(w)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    ang = e * theta
    return Ra @ (np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K)


def _smoothstep(s: float) -> float:
    """Minimum-jerk 0 -> 1 profile."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class ScriptedWalk:
    """A scripted walk over a terrain (see the module docstring).

    Parameters
    ----------
    terrain : Terrain
    config : WalkConfig, optional
    rng : numpy.random.Generator, optional
        Drives the drift random walk; required when a drift sigma is > 0.

    Raises
    ------
    TerrainError
        When no footstep placement fully on a face exists within
        ``placement_search_m`` of a nominal footstep (raised lazily, when
        the walk reaches it).
    """

    def __init__(self, terrain: Terrain, config: WalkConfig | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.terrain = terrain
        self.config = WalkConfig() if config is None else config
        cfg = self.config
        if rng is None and (cfg.drift_sigma_xy_m_per_sqrt_s > 0
                            or cfg.drift_sigma_z_m_per_sqrt_s > 0):
            raise ConfigError("ScriptedWalk: the drift random walk needs a seeded rng "
                              "(numpy.random.default_rng(seed)), or set its sigmas to 0")
        self.rng = rng
        self._dir = np.array([math.cos(cfg.heading_rad), math.sin(cfg.heading_rad)])
        self._left = np.array([-self._dir[1], self._dir[0]])
        self._start = np.asarray(cfg.start_xy_m, dtype=np.float64)
        self._faces = [f.to_foothold() for f in terrain.faces()]
        self._steps: dict[int, Footstep] = {}
        self._steps[0] = self._place(0, "left", 0.0, 0.0, search=False)
        self._steps[-1] = self._place(-1, "right", 0.0, 0.0, search=False)

    # ------------------------------------------------------------ footsteps
    def _foot_corners(self, mid_xy: np.ndarray) -> np.ndarray:
        cfg = self.config
        hl, hw = 0.5 * cfg.foot_length_m, 0.5 * cfg.foot_width_m
        return np.array([mid_xy + a * hl * self._dir + b * hw * self._left
                         for a in (-1, 1) for b in (-1, 1)])

    def _face_under(self, mid_xy: np.ndarray) -> ConvexFoothold | None:
        corners = self._foot_corners(mid_xy)
        best = None
        for f in self._faces:
            if np.all(f.contains_xy(corners, tol=-self.config.edge_margin_m)):
                if best is None or f.height_at(mid_xy) > best.height_at(mid_xy):
                    best = f
        return best

    def _place(self, index: int, side: StanceSide, along_m: float, t_s: float,
               search: bool = True) -> Footstep:
        cfg = self.config
        lateral = (0.5 if side == "left" else -0.5) * cfg.stance_width_m
        base_xy = self._start + lateral * self._left
        shifts = [0.0]
        if search:
            n = int(round(cfg.placement_search_m / 0.01))
            shifts = [0.0] + [s * k * 0.01 for k in range(1, n + 1) for s in (1, -1)]
        for sh in shifts:
            mid = base_xy + (along_m + sh) * self._dir
            face = self._face_under(mid)
            if face is not None:
                return Footstep(index=index, side=side, touchdown_s=t_s,
                                pose=self._foot_pose(mid, face), face_id=face.foothold_id,
                                shift_m=sh)
        raise TerrainError(
            f"ScriptedWalk: no placement for footstep {index} ({side}) fully on a face within "
            f"{cfg.placement_search_m if search else 0.0} m of "
            f"{tuple(np.round(base_xy + along_m * self._dir, 3))}"
        )

    def _foot_pose(self, mid_xy: np.ndarray, face: ConvexFoothold) -> np.ndarray:
        n = face.normal
        x = np.array([self._dir[0], self._dir[1], 0.0])
        x = x - (x @ n) * n
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(n, x), n
        T[:3, 3] = [mid_xy[0], mid_xy[1], float(face.height_at(mid_xy))]
        return T

    def footstep(self, k: int) -> Footstep:
        """Footstep ``k`` (0 and -1: the initial left and right feet), planned on demand."""
        if k < -1:
            raise ConfigError(f"footstep index must be >= -1, got {k}")
        if k not in self._steps:
            cfg = self.config
            T = cfg.step_period_s
            side: StanceSide = "right" if k % 2 == 1 else "left"
            along = cfg.speed_mps * (k * T + 0.5 * T)
            self._steps[k] = self._place(k, side, along, k * T)
        return self._steps[k]

    def _last_step_of(self, side: StanceSide, k: int) -> Footstep:
        """The most recent footstep of ``side`` with index <= k."""
        j = k if (k % 2 == 1) == (side == "right") else k - 1
        if j <= 0:
            return self._steps[0] if side == "left" else self._steps[-1]
        return self.footstep(j)

    # ----------------------------------------------------------------- poses
    def _touchdowns(self, t: float) -> int:
        """Touchdowns in ``(0, t]`` (a touchdown at exactly ``k T`` counts from ``k T``)."""
        return int(math.floor(t / self.config.step_period_s + _TIME_EPS_S))

    def _ground_ref(self, t: float) -> float:
        """Stance height reference: linear between consecutive touchdown heights."""
        T = self.config.step_period_s
        k = self._touchdowns(t)
        z0 = self._step_height(k)
        z1 = self._step_height(k + 1)
        s = min(max(t / T - k, 0.0), 1.0)
        return (1 - s) * z0 + s * z1

    def _step_height(self, k: int) -> float:
        if k <= 0:
            return 0.5 * float(self._steps[0].pose[2, 3] + self._steps[-1].pose[2, 3])
        return float(self.footstep(k).pose[2, 3])

    def _base_position(self, t: float) -> np.ndarray:
        cfg = self.config
        T = cfg.step_period_s
        xy = (self._start + cfg.speed_mps * t * self._dir
              + cfg.sway_amplitude_m * math.sin(math.pi * t / T) * self._left)
        z = (self._ground_ref(t) + cfg.base_height_m
             - cfg.bob_amplitude_m * math.cos(2 * math.pi * t / T))
        return np.array([xy[0], xy[1], z])

    def true_poses(self, t_s: float) -> tuple[np.ndarray, dict[StanceSide, np.ndarray],
                                              StanceSide, dict[StanceSide, bool]]:
        """True pelvis pose, foot poses by side, stance side and contacts at time ``t_s``."""
        cfg = self.config
        T = cfg.step_period_s
        t = float(t_s)
        if not (math.isfinite(t) and t >= 0):
            raise ConfigError(f"time must be finite and >= 0, got {t_s!r}")
        k = self._touchdowns(t)
        phase = max(t - k * T, 0.0)
        stance: StanceSide = "left" if k % 2 == 0 else "right"
        swing: StanceSide = "right" if stance == "left" else "left"
        feet = {stance: self._last_step_of(stance, k).pose}
        double = phase < cfg.t_ds_s - _TIME_EPS_S
        contacts = {stance: True, swing: double}
        lift = self._last_step_of(swing, k).pose
        if double:
            feet[swing] = lift
        else:
            land = self.footstep(k + 1).pose
            s = min(max((phase - cfg.t_ds_s) / cfg.t_ss_s, 0.0), 1.0)
            feet[swing] = self._swing_pose(lift, land, s)
        base = np.eye(4)
        c, s_ = math.cos(cfg.heading_rad), math.sin(cfg.heading_rad)
        base[:3, :3] = [[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]
        base[:3, 3] = self._base_position(t)
        return base, feet, stance, contacts

    def _swing_pose(self, a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
        """Swing foot at phase ``s`` in [0, 1] from pose ``a`` to pose ``b``.

        A minimum-jerk blend plus a ``sin(pi s)`` arc, then lifted where needed
        so that the sole (sampled at 7 points) stays at least
        ``swing_height_m / 4 * sin(pi s)`` above the true terrain below it
        (this keeps the toe off step edges when stepping up and down).
        """
        cfg = self.config
        e = _smoothstep(s)
        T = np.eye(4)
        T[:3, 3] = (1 - e) * a[:3, 3] + e * b[:3, 3]
        dz = abs(b[2, 3] - a[2, 3])
        arc = math.sin(math.pi * s)
        T[2, 3] += (cfg.swing_height_m + 0.5 * dz) * arc
        T[:3, :3] = _interpolate_rotation(a[:3, :3], b[:3, :3], e)
        offs = np.linspace(-0.5, 0.5, 7) * cfg.foot_length_m
        sole = T[:3, 3] + offs[:, None] * T[:3, 0]
        h = self.terrain.height(sole[:, :2])
        if np.any(np.isfinite(h)):
            need = np.nanmax(h - offs * T[2, 0]) + 0.25 * cfg.swing_height_m * arc
            T[2, 3] = max(T[2, 3], float(need))
        return T

    # --------------------------------------------------------------- samples
    def samples(self, duration_s: float, start_index: int = 0) -> Iterator[TrajectorySample]:
        """Samples at ``t = i * time_step_s`` for ``i`` in ``[start_index, duration / dt)``.

        The drift random walk is integrated from ``t = 0`` in every call, so
        the same rng state gives the same samples.
        """
        cfg = self.config
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ConfigError(f"duration_s must be finite and >= 0, got {duration_s!r}")
        dt = cfg.time_step_s
        n = int(math.floor(duration_s / dt + 1e-9))
        drift = np.zeros(3)
        sig = np.array([cfg.drift_sigma_xy_m_per_sqrt_s, cfg.drift_sigma_xy_m_per_sqrt_s,
                        cfg.drift_sigma_z_m_per_sqrt_s]) * math.sqrt(dt)
        prev_k = 0
        for i in range(n):
            t = i * dt
            k = self._touchdowns(t)
            touchdown = k > prev_k
            if i > 0 and self.rng is not None and np.any(sig > 0):
                drift = drift + sig * self.rng.standard_normal(3)
            if touchdown:
                drift = drift + np.array([0.0, 0.0, cfg.touchdown_jump_m * (k - prev_k)])
            prev_k = k
            if i < start_index:
                continue
            base, feet, stance, contacts = self.true_poses(t)
            vel = (self._base_position(t + 1e-4) - self._base_position(max(t - 1e-4, 0.0))) / (
                1e-4 + min(t, 1e-4))
            twist = np.concatenate([vel, np.zeros(3)])
            stamp = int(round(t * 1e9))
            true_state = RobotState(
                header=Header(seq=i, stamp_ns=stamp, frame_id="world"), base_pose=base,
                base_twist=twist, left_foot_pose=feet["left"], right_foot_pose=feet["right"],
                stance=stance, left_contact=contacts["left"], right_contact=contacts["right"])
            shift = np.eye(4)
            shift[:3, 3] = drift
            est_state = RobotState(
                header=Header(seq=i, stamp_ns=stamp, frame_id="odom"), base_pose=shift @ base,
                base_twist=twist, left_foot_pose=shift @ feet["left"],
                right_foot_pose=shift @ feet["right"], stance=stance,
                left_contact=contacts["left"], right_contact=contacts["right"])
            d = drift.copy()
            d.setflags(write=False)
            yield TrajectorySample(index=i, t_s=t, stamp_ns=stamp, true_state=true_state,
                                   estimated_state=est_state, drift_m=d, step_index=k,
                                   touchdown=touchdown)
