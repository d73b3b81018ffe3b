"""Angular-momentum linear inverted pendulum (ALIP) with sagittal ankle torque.

Implements the model pieces of Acosta & Posa 2023, section "Preliminaries":
the continuous dynamics (eq. ``alip``), their exact zero-order-hold
discretisation, the double-stance reset map (eqs. ``cop_input`` to
``full_reset``), the step-to-step map (eq. ``discrete``) and the period-2
reference orbit (section "Reference Design").

State, in the stance frame ``S`` (yaw-frame axes, origin at the stance
contact point)::

    x = [x_com, y_com, L_x, L_y]      (m, m, kg m^2/s, kg m^2/s)

with ``L`` the angular momentum about the contact point. The input ``u`` is
the sagittal ankle torque in N m; it enters ``L_y`` only.

Closed form
-----------
The ALIP matrix satisfies ``A @ A = omega**2 I`` with ``omega = sqrt(g / H)``,
so ``expm(A t) = cosh(omega t) I + sinh(omega t) / omega * A`` and
``A^-1 = A / omega**2``. Every map below uses this identity (exact, no series);
the tests check it against ``scipy.linalg.expm`` and ``solve_ivp``.

Reset-map sign
--------------
The paper writes ``x_+ = x(T_ds) + B_fp (p_+ - p_-)``. Re-expressing the CoM
relative to the *new* stance foot subtracts the step, so this module uses
``x_+ = x(T_ds) - B_fp (p_+ - p_-)`` and ``B_r = B_ds - B_fp``; the tests
check the result against integrating the double-stance dynamics and changing
coordinates by hand.

Examples
--------
>>> import numpy as np
>>> alip = AlipModel(mass_kg=33.0, com_height_m=0.85)
>>> Ad, Bd = alip.discretize(0.04)
>>> Ad.shape, Bd.shape
((4, 4), (4, 1))
>>> orbit = alip.reference_orbit(v_des_mps=(0.3, 0.0), stance_width_m=0.3,
...                              t_ss_s=0.32, t_ds_s=0.10)
>>> A2, B2 = alip.step_to_step(0.32, 0.10)
>>> x_r = A2 @ orbit.x_left + B2 @ orbit.step_from_left[:2]
>>> bool(np.allclose(x_r, orbit.x_right))
True
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from foothold_api.config import check_choice, check_positive
from foothold_api.errors import ConfigError

__all__ = [
    "AlipModel",
    "ResetMap",
    "ReferenceOrbit",
    "ResetHold",
    "stance_sign",
    "STATE_NAMES",
    "SagittalResidual",
]

#: Names of the ALIP state entries, in order.
STATE_NAMES = ("x_com_m", "y_com_m", "L_x_kgm2ps", "L_y_kgm2ps")

ResetHold = Literal["foh", "zoh"]

_EYE4 = np.eye(4)


def _frozen(a: npt.ArrayLike) -> np.ndarray:
    """A read-only float array (cached model matrices are shared)."""
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def stance_sign(stance_side: str) -> float:
    """The paper's ``sigma_n``: -1 in left stance, +1 in right stance.

    In left stance the next (right) foot lands to the right, so the lateral
    step is ``sigma * width`` with ``sigma = -1`` (eq. ``vdes``).

    Raises
    ------
    ValueError
        If ``stance_side`` is not ``"left"`` or ``"right"``.
    """
    if stance_side == "left":
        return -1.0
    if stance_side == "right":
        return 1.0
    raise ValueError(f"stance_side must be 'left' or 'right', got {stance_side!r}")


@dataclass(frozen=True)
class ResetMap:
    """Linear double-stance reset ``x_+ = A_r x_- + B_r (p_+ - p_-)``.

    Attributes
    ----------
    A_r : (4, 4) array
        ``expm(A T_ds)``.
    B_ds : (4, 3) array
        Effect of the step on the state at the end of double stance, still
        expressed about the old stance foot (eq. ``ds_reset``).
    B_fp : (4, 3) array
        Coordinate change to the new stance foot: ``[[I2, 0], [0, 0]]``.
    B_r : (4, 3) array
        ``B_ds - B_fp`` (see the module note on the sign). Its third column
        (step height) is zero: the ALIP height is constant.
    hold : {"foh", "zoh"}
        Centre-of-pressure profile assumed during double stance.
    """

    A_r: np.ndarray
    B_ds: np.ndarray
    B_fp: np.ndarray
    B_r: np.ndarray
    hold: ResetHold

    def apply(self, x_minus: npt.ArrayLike, step: npt.ArrayLike) -> np.ndarray:
        """``x_+`` (4,) from ``x_-`` (4,) and the step ``p_+ - p_-`` (3,) in metres."""
        return self.A_r @ np.asarray(x_minus, float) + self.B_r @ np.asarray(step, float)


@dataclass(frozen=True)
class ReferenceOrbit:
    """Period-2 ALIP orbit for a desired velocity and stance width.

    Attributes
    ----------
    x_left, x_right : (4,) arrays
        ALIP state at the start of single stance on the left / right foot.
    step_from_left, step_from_right : (3,) arrays
        Step vector ``p_{n+1} - p_n`` (m) taken at the end of a left / right
        stance: ``(v_x T, sigma w + v_y T, 0)`` with ``T = T_ss + T_ds``.
    """

    x_left: np.ndarray
    x_right: np.ndarray
    step_from_left: np.ndarray
    step_from_right: np.ndarray

    def start_state(self, stance_side: str) -> np.ndarray:
        """ALIP state (4,) at the start of single stance on ``stance_side``."""
        stance_sign(stance_side)
        return self.x_left if stance_side == "left" else self.x_right

    def step(self, stance_side: str) -> np.ndarray:
        """Step vector (3,) taken at the end of a ``stance_side`` stance."""
        stance_sign(stance_side)
        return self.step_from_left if stance_side == "left" else self.step_from_right


@dataclass(frozen=True)
class AlipModel:
    """ALIP with ankle torque (paper eq. ``alip``).

    Parameters
    ----------
    mass_kg : float
        Robot mass; Cassie is about 33 kg (ANCHOR_FACTS, "Cassie").
    com_height_m : float
        CoM height ``H`` above the contact point; 0.85 m in the authors'
        simulation gains (ANCHOR_FACTS).
    gravity_mps2 : float
        Gravitational acceleration.
    """

    mass_kg: float = 33.0
    com_height_m: float = 0.85
    gravity_mps2: float = 9.81

    def __post_init__(self) -> None:
        for name in ("mass_kg", "com_height_m", "gravity_mps2"):
            check_positive("AlipModel", name, getattr(self, name))

    @property
    def omega(self) -> float:
        """Natural frequency ``sqrt(g / H)`` in 1/s."""
        return math.sqrt(self.gravity_mps2 / self.com_height_m)

    @functools.cached_property
    def A(self) -> np.ndarray:
        """Continuous state matrix (4, 4) of eq. ``alip``."""
        m, H, g = self.mass_kg, self.com_height_m, self.gravity_mps2
        return _frozen(
            [
                [0.0, 0.0, 0.0, 1.0 / (m * H)],
                [0.0, 0.0, -1.0 / (m * H), 0.0],
                [0.0, -m * g, 0.0, 0.0],
                [m * g, 0.0, 0.0, 0.0],
            ]
        )

    @functools.cached_property
    def B(self) -> np.ndarray:
        """Ankle-torque input matrix (4, 1): the torque drives ``L_y``."""
        return _frozen([[0.0], [0.0], [0.0], [1.0]])

    @functools.cached_property
    def B_cop(self) -> np.ndarray:
        """Input matrix (4, 3) of the CoP offset during double stance (eq. ``reset_cont``)."""
        mg = self.mass_kg * self.gravity_mps2
        out = np.zeros((4, 3))
        out[2, 1] = mg
        out[3, 0] = -mg
        return _frozen(out)

    def expm(self, t_s: float | npt.ArrayLike) -> np.ndarray:
        """``expm(A t)``, shape (4, 4), or (..., 4, 4) for an array of times."""
        w = self.omega
        if isinstance(t_s, float | int):
            return math.cosh(w * t_s) * _EYE4 + (math.sinh(w * t_s) / w) * self.A
        t = np.asarray(t_s, dtype=float)
        ch = np.cosh(w * t)[..., None, None]
        sh = (np.sinh(w * t) / w)[..., None, None]
        return ch * np.eye(4) + sh * self.A

    def A_inv(self) -> np.ndarray:
        """``A^-1 = A / omega^2`` (4, 4)."""
        return self._A_inv

    @functools.cached_property
    def _A_inv(self) -> np.ndarray:
        return _frozen(self.A / self.omega**2)

    def discretize(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretisation over ``dt_s`` seconds.

        Returns
        -------
        A_d : (4, 4) array
            ``expm(A dt)``.
        B_d : (4, 1) array
            ``A^-1 (A_d - I) B``.
        """
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        Ad = self.expm(dt_s)
        Bd = self.A_inv() @ (Ad - np.eye(4)) @ self.B
        return Ad, Bd

    def reset_map(self, t_ds_s: float, hold: ResetHold = "foh") -> ResetMap:
        """Double-stance reset map, in the stance frame.

        Parameters
        ----------
        t_ds_s : float
            Double-stance duration ``T_ds`` (s), > 0.
        hold : {"foh", "zoh"}
            ``"foh"``: the CoP moves linearly from the old to the new foot
            (eq. ``cop_input``, the paper's choice). ``"zoh"``: the CoP jumps
            to the new foot at the start of double stance (an option the
            authors' code keeps; ANCHOR_FACTS).
        """
        check_positive("reset_map", "t_ds_s", t_ds_s)
        check_choice("reset_map", "hold", hold, ("foh", "zoh"))
        Ar = self.expm(t_ds_s)
        Ainv = self.A_inv()
        eye = np.eye(4)
        if hold == "foh":
            Ar_inv = self.expm(-t_ds_s)
            B_ds = Ar @ Ainv @ ((1.0 / t_ds_s) * Ainv @ (eye - Ar_inv) - Ar_inv) @ self.B_cop
        else:
            B_ds = Ainv @ (Ar - eye) @ self.B_cop
        B_fp = np.zeros((4, 3))
        B_fp[0, 0] = B_fp[1, 1] = 1.0
        return ResetMap(A_r=Ar, B_ds=B_ds, B_fp=B_fp, B_r=B_ds - B_fp, hold=hold)

    def step_to_step(
        self, t_ss_s: float, t_ds_s: float, hold: ResetHold = "foh"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step-to-step map ``x_{n+1,1} = A_s x_{n,1} + B_s p_xy`` (eq. ``discrete``).

        Zero ankle torque during single stance. ``p_xy`` is the step (2,) in
        the stance frame.

        Returns
        -------
        A_s : (4, 4) array
            ``expm(A (T_ss + T_ds))``.
        B_s : (4, 2) array
            ``B_r[:, :2]``.
        """
        check_positive("step_to_step", "t_ss_s", t_ss_s)
        reset = self.reset_map(t_ds_s, hold)
        return reset.A_r @ self.expm(t_ss_s), reset.B_r[:, :2].copy()

    def reference_orbit(
        self,
        v_des_mps: npt.ArrayLike,
        stance_width_m: float,
        t_ss_s: float,
        t_ds_s: float,
        hold: ResetHold = "foh",
    ) -> ReferenceOrbit:
        """Period-2 orbit of section "Reference Design".

        Footsteps follow ``p_{n+1} = p_n + v_d T + sigma_n w e_y`` (eq.
        ``vdes``); the orbit solves ``x_1 = A_s (A_s x_1 + B_s u_0) + B_s u_1``
        for the start state of each stance, with zero ankle torque.

        Parameters
        ----------
        v_des_mps : (2,) array_like
            Desired average velocity (m/s) in the yaw frame.
        stance_width_m : float
            Lateral distance ``w`` between the feet (m), >= 0.
        t_ss_s, t_ds_s : float
            Single- and double-stance durations (s).
        """
        v = np.asarray(v_des_mps, dtype=float)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"v_des_mps must be a finite (2,) vector, got {v_des_mps!r}")
        if not (math.isfinite(stance_width_m) and stance_width_m >= 0):
            raise ConfigError(f"stance_width_m must be >= 0, got {stance_width_m!r}")
        A_s, B_s = self.step_to_step(t_ss_s, t_ds_s, hold)
        T = t_ss_s + t_ds_s
        u_left = np.array([v[0] * T, stance_sign("left") * stance_width_m + v[1] * T])
        u_right = np.array([v[0] * T, stance_sign("right") * stance_width_m + v[1] * T])
        # Left stance first: x_R = A x_L + B u_L, x_L = A x_R + B u_R.
        lhs = np.eye(4) - A_s @ A_s
        x_left = np.linalg.solve(lhs, A_s @ B_s @ u_left + B_s @ u_right)
        x_right = A_s @ x_left + B_s @ u_left
        return ReferenceOrbit(
            x_left=x_left,
            x_right=x_right,
            step_from_left=np.append(u_left, 0.0),
            step_from_right=np.append(u_right, 0.0),
        )


class SagittalResidual:
    """Per-tick average, over stances, of what the ALIP's sagittal row leaves out.

    The ALIP (eq. ``alip``) has ``dL_y/dt = m g x + u``. On the robot the ground
    moment about the contact point differs from the planned ``u`` (the centre of
    pressure sits behind the foot frame, docs/walking.md), so this tracks the
    residual ``r = dL_y/dt - m g x - u`` over each tick interval of single stance
    and keeps an exponential average per tick index: ``profile[k]`` is the mean
    residual over the interval from tick ``k - 1`` to tick ``k`` of a stance.

    Over one interval of length ``dt`` the estimate is
    ``r = (L_k - L_{k-1}) / dt - m g (x_{k-1} + x_k) / 2 - u_{k-1}``
    (trapezoidal ``x``; ``u`` held over the interval, as the controller applies
    it). On exact ALIP motion with a constant extra moment ``d`` it returns
    ``d`` up to ``O(dt^2)`` (tests/controller_client/test_alip.py).

    Parameters
    ----------
    mass_kg, gravity_mps2 : float
        ``m`` and ``g`` of the ALIP.
    dt_s : float
        Control period (s).
    n_ticks : int
        Length of the profile (ticks; at least the longest stance).
    alpha : float
        Weight of the newest stance in the average, in (0, 1].
    """

    __slots__ = ("_mg", "dt_s", "alpha", "profile", "_prev_k", "_prev_x", "_prev_l",
                 "_prev_u")

    def __init__(self, mass_kg: float, gravity_mps2: float, dt_s: float, n_ticks: int,
                 alpha: float) -> None:
        check_positive("SagittalResidual", "mass_kg", mass_kg)
        check_positive("SagittalResidual", "gravity_mps2", gravity_mps2)
        check_positive("SagittalResidual", "dt_s", dt_s)
        if not (isinstance(n_ticks, int) and n_ticks >= 1):
            raise ConfigError(f"SagittalResidual.n_ticks must be an int >= 1, got {n_ticks!r}")
        if not (0.0 < alpha <= 1.0):
            raise ConfigError(f"SagittalResidual.alpha must be in (0, 1], got {alpha!r}")
        self._mg = float(mass_kg) * float(gravity_mps2)
        self.dt_s = float(dt_s)
        self.alpha = float(alpha)
        #: (n_ticks,) mean residual (N m) of each tick interval of a stance.
        self.profile = np.zeros(n_ticks)
        self._prev_k = -2
        self._prev_x = self._prev_l = self._prev_u = 0.0

    def break_sequence(self) -> None:
        """Forget the last sample (a stance switch, an impact): the next one starts anew."""
        self._prev_k = -2

    def update(self, k: int, x_m: float, l_y: float, u_nm: float) -> None:
        """Record tick ``k`` of the stance: CoM ``x`` (m) and ``L_y`` (kg m^2/s) about the
        contact point, and the ankle torque ``u`` (N m) applied from this tick on.

        A residual is taken only when the previous call was tick ``k - 1`` of the
        same sequence (see :meth:`break_sequence`).
        """
        if not (math.isfinite(x_m) and math.isfinite(l_y) and math.isfinite(u_nm)):
            raise ValueError(f"SagittalResidual.update: non-finite input {(x_m, l_y, u_nm)!r}")
        if k == self._prev_k + 1 and 0 < k < len(self.profile):
            r = ((l_y - self._prev_l) / self.dt_s - 0.5 * self._mg * (self._prev_x + x_m)
                 - self._prev_u)
            old = float(self.profile[k])
            self.profile[k] = old + self.alpha * (r - old)
        self._prev_k = k
        self._prev_x, self._prev_l, self._prev_u = x_m, l_y, u_nm

    def mean_moment(self, n_ticks: int) -> float:
        """Mean residual (N m) over ticks ``1..n_ticks`` of a stance (``n_ticks`` >= 1,
        cut to the profile's length): the constant moment that gives the same momentum."""
        if not (isinstance(n_ticks, int) and n_ticks >= 1):
            raise ValueError(f"SagittalResidual.mean_moment: n_ticks must be an int >= 1, "
                             f"got {n_ticks!r}")
        return float(self.profile[1:n_ticks + 1].mean()) if len(self.profile) > 1 else 0.0

    def remaining_impulse(self, k: int) -> float:
        """The residual's expected momentum from tick ``k`` to the end of the profile,
        ``dt * sum(profile[k+1:])`` (kg m^2/s)."""
        return float(self.profile[max(k, 0) + 1:].sum()) * self.dt_s
