"""Stance-foot drift correction: a gtsam fixed-lag smoother and the paper's baseline.

Acosta & Posa (2023, "Drift Correction using the Stance Foot"): Cassie's
state estimate drifts upward at every touchdown, and with one forward camera
the terrain under and behind the robot is mapped too low. Before each point
cloud update they shift the elevation map by the difference between the map
height and the current stance foot; their code takes the median map height in
a 7.5 cm square at the foot and applies the shift only when it is under
2.5 cm (``ANCHOR_FACTS.md``). That rule is :class:`StanceFootBaseline`.

:class:`DriftEstimator` estimates the same quantity with a
``gtsam.BatchFixedLagSmoother``: one offset variable per stance phase (plus,
by default, the mean drift per touchdown), a random-walk transition whose
variance grows with elapsed time and with each touchdown impact, one robust
(Cauchy or Huber) measurement factor per stance phase, and gates for invalid,
uncertain or rough cells under the foot.

Sign convention
---------------
Let ``z_odom`` be a height in the state estimator's (drifting) ``odom``
frame and ``z_map`` the same point's height in the frame the elevation map
is kept in. Both correctors estimate::

    offset_m = z_odom - z_map

so that

* a map height is published in odom as ``h_map + offset_m``;
* an incoming point (odom) is fused into a fixed-frame map as
  ``z_odom - offset_m``;
* a map kept in odom by shifting it in place (the paper's way,
  ``ElevationMap.shift_heights``) is shifted by ``offset_m - applied_m``
  before each cloud update, where ``applied_m`` is the sum of the shifts
  applied so far; pass that sum as :attr:`FootPatch.map_shift_m`.

Upward odom drift (the foot reads higher than the terrain it stands on) gives
a positive offset. Each stance-foot measurement is
``z = foot_z_odom - (median(patch heights) - map_shift_m)``.

The map frame is the odom frame at the moment the estimator is created
(offset 0). The module also holds a small closed-loop drift simulation
(:func:`simulate_drift`) used by the tests and ``footholds bench drift``.

Examples
--------
>>> import numpy as np
>>> est = DriftEstimator()
>>> flat = FootPatch(heights_m=np.zeros(9), variances_m2=np.full(9, 1e-5))
>>> r = est.update(0.0, "left", np.array([0.0, 0.1, 0.0]), True, flat)
>>> r.accepted, abs(r.offset_m) < 1e-9
(True, True)
>>> r = est.update(0.41, "right", np.array([0.3, -0.1, 0.01]), True, flat)
>>> r.accepted, 0.0 < r.offset_m <= 0.01
(True, True)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import B, X

from foothold_api.config import check_choice, check_nonnegative, check_positive, check_range
from foothold_api.errors import ConfigError, FootholdsError
from foothold_api.messages import StanceSide

__all__ = [
    "DriftInputError",
    "FootPatch",
    "DriftEstimate",
    "DriftCorrector",
    "DriftEstimatorConfig",
    "DriftEstimator",
    "StanceFootBaselineConfig",
    "StanceFootBaseline",
    "DriftConfig",
    "make_drift_corrector",
    "PatchSampler",
    "foot_patch_from_map",
    "DriftScenario",
    "DriftSimResult",
    "TerrainGrid",
    "WalkEvent",
    "run_drift_loop",
    "simulate_drift",
]

logger = logging.getLogger(__name__)

#: Side of the authors' median square at the foot (ANCHOR_FACTS.md, their code).
AUTHORS_PATCH_SIDE_M = 0.075
#: The authors apply the stance-foot shift only when it is under this (ANCHOR_FACTS.md).
AUTHORS_MAX_CORRECTION_M = 0.025
#: Normal-consistency factor of the interquartile range (IQR / 1.349 = sigma for a Gaussian).
_IQR_TO_SIGMA = 1.0 / 1.349


def _vec(x: float) -> npt.NDArray[np.float64]:
    """A scalar as a gtsam 1-vector value.

    The variables are ``Vector`` (dimension 1), not ``Double``: in the gtsam 4.3
    wheel ``Values.insert(key, float)`` costs about 50-90 us (pybind11 tries ~40
    overloads first) against about 2 us for a 1-element array.
    """
    return np.array([x], dtype=np.float64)


def _quantile_sorted(a: npt.NDArray[np.float64], q: float) -> float:
    """``numpy.quantile(a, q)`` (linear interpolation) of a sorted non-empty 1-D array.

    About 20x cheaper than ``numpy.median`` / ``numpy.percentile`` on a 9-cell patch.
    """
    pos = q * (a.size - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, a.size - 1)
    return float(a[lo] + (pos - lo) * (a[hi] - a[lo]))


class DriftInputError(FootholdsError, ValueError):
    """A drift corrector was called with malformed input (shape, NaN, time going backwards)."""


# --------------------------------------------------------------------------------------
# Inputs and outputs
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FootPatch:
    """Elevation-map cells under the stance foot's contact patch.

    Parameters
    ----------
    heights_m : (n,) or (h, w) array_like of float
        Cell heights as stored in the map, m. Invalid cells may hold NaN.
    variances_m2 : array_like of float, same shape
        Cell height variances, m^2.
    valid : array_like of bool, same shape, optional
        Which cells hold a measurement. Cells with non-finite height or
        variance, or negative variance, are invalid regardless.
    map_shift_m : float
        Sum of the vertical shifts already applied to the stored map (m), so
        that the map-frame height of a cell is ``heights_m - map_shift_m``.
        Zero for a map kept in a fixed frame.

    Attributes
    ----------
    n_cells, n_valid : int
        Cell count and valid cell count.
    median_height_m : float
        Median of the valid stored heights (NaN when none is valid).
    median_variance_m2 : float
        Median of the valid variances (NaN when none is valid).
    spread_m : float
        Robust spread of the valid heights, IQR / 1.349 (a Gaussian's sigma);
        large when the patch straddles an edge or a hole. 0 for < 2 cells.

    Examples
    --------
    >>> p = FootPatch(np.array([0.0, 0.0, np.nan, 0.05]), np.full(4, 1e-4))
    >>> p.n_valid, round(p.median_height_m, 3), p.valid_fraction
    (3, 0.0, 0.75)
    """

    heights_m: npt.NDArray[np.float64]
    variances_m2: npt.NDArray[np.float64]
    valid: npt.NDArray[np.bool_] | None = None
    map_shift_m: float = 0.0
    n_cells: int = field(init=False)
    n_valid: int = field(init=False)
    median_height_m: float = field(init=False)
    median_variance_m2: float = field(init=False)
    spread_m: float = field(init=False)

    def __post_init__(self) -> None:
        h = np.asarray(self.heights_m, dtype=np.float64).ravel()
        v = np.asarray(self.variances_m2, dtype=np.float64).ravel()
        if h.size == 0:
            raise DriftInputError("FootPatch.heights_m: empty patch")
        if v.shape != h.shape:
            raise DriftInputError(
                f"FootPatch.variances_m2: {v.size} values for {h.size} heights"
            )
        ok = np.isfinite(h) & np.isfinite(v) & (v >= 0.0)
        if self.valid is not None:
            m = np.asarray(self.valid)
            if m.dtype != np.bool_:
                raise DriftInputError(f"FootPatch.valid: expected bool, got {m.dtype}")
            m = m.ravel()
            if m.shape != h.shape:
                raise DriftInputError(f"FootPatch.valid: {m.size} flags for {h.size} heights")
            ok &= m
        shift = float(self.map_shift_m)
        if not math.isfinite(shift):
            raise DriftInputError(f"FootPatch.map_shift_m must be finite, got {shift!r}")
        for a in (h, v, ok):
            a.setflags(write=False)
        hv = np.sort(h[ok])
        if hv.size:
            med_h = _quantile_sorted(hv, 0.5)
            med_v = _quantile_sorted(np.sort(v[ok]), 0.5)
            iqr = _quantile_sorted(hv, 0.75) - _quantile_sorted(hv, 0.25)
            spread = iqr * _IQR_TO_SIGMA
        else:
            med_h = med_v = math.nan
            spread = 0.0
        set_ = object.__setattr__
        set_(self, "heights_m", h)
        set_(self, "variances_m2", v)
        set_(self, "valid", ok)
        set_(self, "map_shift_m", shift)
        set_(self, "n_cells", int(h.size))
        set_(self, "n_valid", int(hv.size))
        set_(self, "median_height_m", med_h)
        set_(self, "median_variance_m2", med_v)
        set_(self, "spread_m", spread)

    @property
    def valid_fraction(self) -> float:
        """Share of the patch's cells that are valid, in [0, 1]."""
        return self.n_valid / self.n_cells

    @property
    def median_map_frame_m(self) -> float:
        """Median height in the map frame, ``median_height_m - map_shift_m`` (m)."""
        return self.median_height_m - self.map_shift_m


@dataclass(frozen=True)
class DriftEstimate:
    """Result of one drift-corrector update.

    Attributes
    ----------
    offset_m : float
        Current estimate of ``z_odom - z_map`` (m); see the module's sign convention.
    sigma_m : float
        Its standard deviation (m). For :class:`StanceFootBaseline`, which has
        no uncertainty model, the map's own cell sigma at the last correction.
    accepted : bool
        Whether this call's stance-foot measurement was used.
    reason : str
        Why (``"measurement"``, ``"downweighted"``, ``"corrected"``,
        ``"invalid_cells"``, ``"uncertain_cells"``, ``"rough_patch"``,
        ``"no_patch"``, ``"phase_measured"``, ``"correction_too_large"``).
    innovation_m : float
        Measurement minus the prediction before this update (m); NaN when no
        measurement was formed.
    """

    offset_m: float
    sigma_m: float
    accepted: bool
    reason: str
    innovation_m: float = math.nan


@runtime_checkable
class DriftCorrector(Protocol):
    """What the mapping pipeline needs from a drift corrector."""

    def update(
        self,
        t_s: float,
        stance_side: StanceSide,
        stance_foot_position_odom: npt.ArrayLike,
        touchdown: bool,
        patch: FootPatch | None,
    ) -> DriftEstimate:
        """Take the stance foot and the map under it at time ``t_s``; return the offset."""
        ...

    def reset(self) -> None:
        """Forget everything; the offset returns to 0."""
        ...

    @property
    def estimate(self) -> DriftEstimate:
        """The most recent estimate (offset 0 before the first update)."""
        ...


class _InputChecker:
    """Shared validation of ``update`` arguments and stance-phase bookkeeping."""

    def __init__(self, owner: str) -> None:
        self._owner = owner
        self._last_t: float | None = None
        self._last_side: str | None = None
        self.phase = -1

    def reset(self) -> None:
        self._last_t = None
        self._last_side = None
        self.phase = -1

    def check(
        self,
        t_s: float,
        stance_side: str,
        foot: npt.ArrayLike,
        touchdown: bool,
        patch: FootPatch | None,
    ) -> tuple[float, float, bool]:
        """Validate; return (t, foot z, whether a new stance phase starts)."""
        o = self._owner
        t = float(t_s)
        if not math.isfinite(t):
            raise DriftInputError(f"{o}.update: t_s must be finite, got {t_s!r}")
        if self._last_t is not None and t < self._last_t:
            raise DriftInputError(f"{o}.update: time went backwards ({t} < {self._last_t})")
        if stance_side not in ("left", "right"):
            raise DriftInputError(
                f"{o}.update: stance_side must be 'left' or 'right', got {stance_side!r}"
            )
        p = np.asarray(foot, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise DriftInputError(
                f"{o}.update: stance_foot_position_odom must be a finite (3,) array, got {p!r}"
            )
        if not isinstance(touchdown, bool | np.bool_):
            raise DriftInputError(f"{o}.update: touchdown must be a bool, got {touchdown!r}")
        if patch is not None and not isinstance(patch, FootPatch):
            raise DriftInputError(f"{o}.update: patch must be a FootPatch or None")
        new_phase = bool(touchdown) or self._last_side is None or stance_side != self._last_side
        if new_phase:
            self.phase += 1
        self._last_t = t
        self._last_side = stance_side
        return t, float(p[2]), new_phase


# --------------------------------------------------------------------------------------
# The smoother
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriftEstimatorConfig:
    """Configuration of :class:`DriftEstimator` (SI units as named).

    The paper gives no noise figures for its correction; values not cited
    below are engineering choices, sized for Cassie's gait (T_ss + T_ds =
    0.31 + 0.10 s per step, ANCHOR_FACTS.md) and a drift of about 1 cm per
    touchdown (the size used by the issue's acceptance tests).

    Attributes
    ----------
    lag_s : float
        Fixed-lag window of the smoother (s). 2 s holds about 5 stance phases
        at 0.41 s per step; older variables are marginalised.
    initial_offset_sigma_m : float
        Prior sigma of the offset at creation (m). Small: the map frame is
        defined as the odom frame at that time.
    estimate_impact_bias : bool
        Also estimate the mean drift per touchdown. The paper reports a
        *consistent* upward drift at each impact; a zero-mean random walk
        lags behind such a drift by about (1 - K) / K steps' worth.
    initial_bias_sigma_m : float
        Prior sigma of the drift per touchdown (m).
    bias_walk_sigma_m : float
        Random walk of the drift per touchdown, per touchdown (m).
    impact_sigma_m : float
        Random jump of the offset at each touchdown around the mean drift (m).
    time_walk_sigma_m_per_sqrt_s : float
        Random walk of the offset with elapsed time (m / sqrt(s)).
    contact_sigma_m : float
        Noise of the stance foot's height against the ground it stands on (m):
        contact-point geometry, sole compliance, kinematics.
    max_cell_sigma_m : float
        Gate: reject when the median cell sigma in the patch exceeds this (m).
        0.03 m is ANYbotics elevation_mapping's upper variance clamp
        (0.03^2 m^2, ANCHOR_FACTS.md): such a cell carries no information.
    min_valid_fraction : float
        Gate: reject when fewer cells than this share of the patch are valid.
    max_patch_spread_m : float
        Gate: reject when the robust spread of the patch heights exceeds this
        (m): the foot straddles an edge or a hole. ``inf`` disables the gate;
        the spread still inflates the measurement variance.
    robust_kernel : {"cauchy", "huber", "none"}
        M-estimator on the whitened measurement residual.
    robust_k : float
        Kernel width in sigmas. The 95 %-efficiency constants of Holland &
        Welsch (1977) are 2.3849 (Cauchy) and 1.345 (Huber); the default
        Cauchy k = 1 is narrower on purpose: on the synthetic 1 cm per step
        walk a single 5 cm wrong stance (foot in grass) moved the estimate
        9.9 mm at k = 2.3849, 4.7 mm at 1.5 and 2.6 mm at 1.0 (22.8 mm without
        a kernel; Huber 1.345: 12.2 mm), while the map error under 2 cm
        Gaussian contact noise stayed within 0.3 mm of the no-kernel value.
    max_iterations : int
        Levenberg-Marquardt iterations per smoother update.
    """

    lag_s: float = 2.0
    initial_offset_sigma_m: float = 0.005
    estimate_impact_bias: bool = True
    initial_bias_sigma_m: float = 0.02
    bias_walk_sigma_m: float = 0.001
    impact_sigma_m: float = 0.004
    time_walk_sigma_m_per_sqrt_s: float = 0.002
    contact_sigma_m: float = 0.01
    max_cell_sigma_m: float = 0.03
    min_valid_fraction: float = 0.5
    max_patch_spread_m: float = 0.03
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    robust_k: float = 1.0
    max_iterations: int = 20

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_positive(o, "lag_s", self.lag_s)
        check_positive(o, "initial_offset_sigma_m", self.initial_offset_sigma_m)
        check_positive(o, "initial_bias_sigma_m", self.initial_bias_sigma_m)
        check_positive(o, "bias_walk_sigma_m", self.bias_walk_sigma_m)
        check_nonnegative(o, "impact_sigma_m", self.impact_sigma_m)
        check_nonnegative(o, "time_walk_sigma_m_per_sqrt_s", self.time_walk_sigma_m_per_sqrt_s)
        check_positive(o, "contact_sigma_m", self.contact_sigma_m)
        check_positive(o, "max_cell_sigma_m", self.max_cell_sigma_m)
        check_range(o, "min_valid_fraction", self.min_valid_fraction, 0.0, 1.0)
        if not (self.max_patch_spread_m > 0):
            raise ConfigError(f"{o}.max_patch_spread_m must be > 0, got {self.max_patch_spread_m}")
        check_choice(o, "robust_kernel", self.robust_kernel, ("cauchy", "huber", "none"))
        check_positive(o, "robust_k", self.robust_k)
        if isinstance(self.max_iterations, bool) or self.max_iterations < 1:
            raise ConfigError(f"{o}.max_iterations must be >= 1, got {self.max_iterations}")
        if not isinstance(self.estimate_impact_bias, bool):
            raise ConfigError(f"{o}.estimate_impact_bias must be a bool")
        if self.impact_sigma_m == 0 and self.time_walk_sigma_m_per_sqrt_s == 0:
            raise ConfigError(
                f"{o}: impact_sigma_m and time_walk_sigma_m_per_sqrt_s cannot both be 0 "
                "(the offset could never move)"
            )


class DriftEstimator:
    """Fixed-lag smoother over the odom-to-map vertical offset (gtsam).

    Variables, created only when a stance phase yields an accepted
    measurement (so a gated phase costs no gtsam work):

    * ``x_k``: offset ``z_odom - z_map`` (m) during stance phase k;
    * ``b_k``: mean drift per touchdown (m), if ``estimate_impact_bias``.

    Factors between consecutive variables j -> k spanning ``n`` touchdowns
    and ``dt`` seconds::

        x_k = x_j + n b_j + w,  var(w) = n s_imp^2 + q_t dt + s_bw^2 sum_{i<n} i^2
        b_k = b_j + v,          var(v) = n s_bw^2

    (the first as an exact linear ``JacobianFactor`` wrapped in a
    ``LinearContainerFactor``; without the bias, a ``BetweenFactorVector``)
    and one robust measurement ``x_k = z`` per stance phase with variance
    ``contact^2 + median cell variance + spread^2``. Between measurements the
    estimate is the prediction through the same model.

    Parameters
    ----------
    config : DriftEstimatorConfig, optional

    Notes
    -----
    Pitch and roll biases of the map are not estimated: the stance foot gives
    one height per step, and the footholds of straight walking are almost
    collinear, so a roll bias is unobservable and a pitch bias is confounded
    with the per-step drift that ``b_k`` already models.
    """

    def __init__(self, config: DriftEstimatorConfig | None = None) -> None:
        self.config = config if config is not None else DriftEstimatorConfig()
        cfg = self.config
        if cfg.robust_kernel == "cauchy":
            self._kernel: (
                gtsam.noiseModel.mEstimator.Cauchy | gtsam.noiseModel.mEstimator.Huber | None
            ) = (
                gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.robust_k)
            )
        elif cfg.robust_kernel == "huber":
            self._kernel = gtsam.noiseModel.mEstimator.Huber.Create(cfg.robust_k)
        else:
            self._kernel = None
        self._lm = gtsam.LevenbergMarquardtParams()
        self._lm.setMaxIterations(cfg.max_iterations)
        self._bias_noise_cache: dict[int, gtsam.noiseModel.Base] = {}
        self._a_pos = np.ones((1, 1))
        self._a_neg = -np.ones((1, 1))
        self._zero = np.zeros(1)
        self._checker = _InputChecker(type(self).__name__)
        self.reset()

    # ---- public ------------------------------------------------------------------

    def reset(self) -> None:
        """Forget all measurements; the offset returns to 0 at the next update."""
        self._smoother = gtsam.BatchFixedLagSmoother(self.config.lag_s, self._lm)
        self._checker.reset()
        self._started = False
        self._var_index = -1  # index of the newest gtsam variable
        self._var_phase = -1  # stance phase it belongs to
        self._var_t = 0.0
        self._var_touchdowns = 0  # touchdown count at the newest variable
        self._measured_phase = False  # whether the newest variable has a measurement
        self._touchdowns = 0
        self._mean = np.zeros(2)  # (offset, bias) at the newest variable
        self._cov = np.diag([self.config.initial_offset_sigma_m**2,
                             self.config.initial_bias_sigma_m**2])
        self._estimate = DriftEstimate(0.0, self.config.initial_offset_sigma_m, False, "start")

    @property
    def estimate(self) -> DriftEstimate:
        """The most recent estimate."""
        return self._estimate

    @property
    def impact_bias_m(self) -> float:
        """Estimated mean drift per touchdown (m); 0 when not estimated."""
        return float(self._mean[1]) if self.config.estimate_impact_bias else 0.0

    def update(
        self,
        t_s: float,
        stance_side: StanceSide,
        stance_foot_position_odom: npt.ArrayLike,
        touchdown: bool,
        patch: FootPatch | None,
    ) -> DriftEstimate:
        """Take one stance-foot observation; return the current offset estimate.

        Parameters
        ----------
        t_s : float
            Time (s), non-decreasing across calls.
        stance_side : {"left", "right"}
            The stance foot. A change of side starts a new stance phase too.
        stance_foot_position_odom : (3,) array_like
            Stance foot contact point in odom (m); only z enters the estimate.
        touchdown : bool
            True on the first call of a new stance phase.
        patch : FootPatch or None
            Map cells under the foot, or None when the map has none there.

        Returns
        -------
        DriftEstimate

        Raises
        ------
        DriftInputError
            On malformed input or time going backwards.
        """
        t, foot_z, new_phase = self._checker.check(
            t_s, stance_side, stance_foot_position_odom, touchdown, patch
        )
        cfg = self.config
        if not self._started:
            self._start(t)
        elif new_phase:
            self._touchdowns += 1
        phase = self._checker.phase

        reason = self._gate(patch, phase)
        if reason is not None or patch is None:
            mean, var = self._predict(t)
            self._estimate = DriftEstimate(mean, math.sqrt(var), False, reason or "no_patch")
            return self._estimate
        z = foot_z - patch.median_map_frame_m
        r_var = cfg.contact_sigma_m**2 + patch.median_variance_m2 + patch.spread_m**2
        pred_mean, _ = self._predict(t)
        self._add_measurement(t, phase, z, r_var)
        sigma_r = math.sqrt(r_var)
        u = (z - self._mean[0]) / sigma_r
        weight = 1.0 if self._kernel is None else float(self._kernel.weight(u))
        reason = "measurement" if weight >= 0.5 else "downweighted"
        self._estimate = DriftEstimate(
            float(self._mean[0]), math.sqrt(self._cov[0, 0]), True, reason, z - pred_mean
        )
        if reason == "downweighted":
            logger.debug("drift: measurement %.4f m downweighted (w=%.3f)", z, weight)
        return self._estimate

    # ---- internals ---------------------------------------------------------------

    def _gate(self, patch: FootPatch | None, phase: int) -> str | None:
        cfg = self.config
        if phase == self._var_phase and self._var_index >= 0 and self._measured_phase:
            return "phase_measured"
        if patch is None or patch.n_valid == 0:
            return "no_patch" if patch is None else "invalid_cells"
        if patch.valid_fraction < cfg.min_valid_fraction:
            return "invalid_cells"
        if patch.median_variance_m2 > cfg.max_cell_sigma_m**2:
            return "uncertain_cells"
        if patch.spread_m > cfg.max_patch_spread_m:
            return "rough_patch"
        return None

    def _start(self, t: float) -> None:
        """Create x_0 (and b_0) with their priors at the first call."""
        cfg = self.config
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        g.add(gtsam.PriorFactorVector(
            X(0), _vec(0.0), gtsam.noiseModel.Isotropic.Sigma(1, cfg.initial_offset_sigma_m)))
        v.insert(X(0), _vec(0.0))
        ts.insert((X(0), t))
        if cfg.estimate_impact_bias:
            g.add(gtsam.PriorFactorVector(
                B(0), _vec(0.0), gtsam.noiseModel.Isotropic.Sigma(1, cfg.initial_bias_sigma_m)))
            v.insert(B(0), _vec(0.0))
            ts.insert((B(0), t))
        self._smoother.update(g, v, ts)
        self._started = True
        self._var_index = 0
        self._var_phase = self._checker.phase
        self._var_t = t
        self._var_touchdowns = self._touchdowns
        self._measured_phase = False

    def _transition(self, n: int, dt: float) -> tuple[float, float]:
        """Process variances (offset, bias) over ``n`` touchdowns and ``dt`` seconds."""
        cfg = self.config
        var_x = n * cfg.impact_sigma_m**2 + cfg.time_walk_sigma_m_per_sqrt_s**2 * dt
        var_b = 0.0
        if cfg.estimate_impact_bias:
            var_b = n * cfg.bias_walk_sigma_m**2
            var_x += cfg.bias_walk_sigma_m**2 * (n - 1) * n * (2 * n - 1) / 6.0
        return var_x, var_b

    def _predict(self, t: float) -> tuple[float, float]:
        """Mean and variance of the offset at time ``t`` from the newest variable."""
        n = self._touchdowns - self._var_touchdowns
        dt = max(t - self._var_t, 0.0)
        var_x, _ = self._transition(n, dt)
        if self.config.estimate_impact_bias:
            h = np.array([1.0, float(n)])
            return float(h @ self._mean), float(h @ self._cov @ h) + var_x
        return float(self._mean[0]), float(self._cov[0, 0]) + var_x

    def _measurement_noise(self, r_var: float) -> gtsam.noiseModel.Base:
        base = gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(r_var))
        if self._kernel is None:
            return base
        return gtsam.noiseModel.Robust.Create(self._kernel, base)

    def _add_measurement(self, t: float, phase: int, z: float, r_var: float) -> None:
        cfg = self.config
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        if phase == self._var_phase:
            k = self._var_index  # the initial variable's own phase: measure it directly
        else:
            j, k = self._var_index, self._var_index + 1
            n = self._touchdowns - self._var_touchdowns
            dt = max(t - self._var_t, 0.0)
            var_x, var_b = self._transition(n, dt)
            x0, b0 = float(self._mean[0]), float(self._mean[1])
            sx = gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(var_x))
            if cfg.estimate_impact_bias:
                jf = gtsam.JacobianFactor(
                    X(j), self._a_neg, B(j), -float(n) * self._a_pos, X(k), self._a_pos,
                    self._zero, sx,
                )
                lin = gtsam.Values()
                lin.insert(X(j), _vec(x0))
                lin.insert(B(j), _vec(b0))
                lin.insert(X(k), _vec(x0 + n * b0))
                g.add(gtsam.LinearContainerFactor(jf, lin))
                g.add(gtsam.BetweenFactorVector(B(j), B(k), self._zero, self._bias_noise(n, var_b)))
                v.insert(B(k), _vec(b0))
                ts.insert((B(k), t))
            else:
                g.add(gtsam.BetweenFactorVector(X(j), X(k), self._zero, sx))
            v.insert(X(k), _vec(x0 + n * b0 if cfg.estimate_impact_bias else x0))
            ts.insert((X(k), t))
        g.add(gtsam.PriorFactorVector(X(k), _vec(z), self._measurement_noise(r_var)))
        self._smoother.update(g, v, ts)
        est = self._smoother.calculateEstimate()
        marg = gtsam.Marginals(self._smoother.getFactors(), est)
        if cfg.estimate_impact_bias:
            keys = gtsam.KeyVector([X(k), B(k)])
            self._cov = np.array(marg.jointMarginalCovariance(keys).fullMatrix())
            self._mean = np.array([est.atVector(X(k))[0], est.atVector(B(k))[0]])
        else:
            self._cov = np.array([[marg.marginalCovariance(X(k))[0, 0], 0.0], [0.0, 0.0]])
            self._mean = np.array([est.atVector(X(k))[0], 0.0])
        self._var_index = k
        self._var_phase = phase
        self._var_t = t
        self._var_touchdowns = self._touchdowns
        self._measured_phase = True

    def _bias_noise(self, n: int, var_b: float) -> gtsam.noiseModel.Base:
        """Bias random-walk noise models are reused: n is almost always 1 or 2."""
        model = self._bias_noise_cache.get(n)
        if model is None:
            model = gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(var_b))
            self._bias_noise_cache[n] = model
        return model


# --------------------------------------------------------------------------------------
# The paper's baseline
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StanceFootBaselineConfig:
    """Configuration of :class:`StanceFootBaseline` (the authors' rule).

    Attributes
    ----------
    max_correction_m : float
        Apply the shift only when ``|foot - map| <`` this (m); 2.5 cm in the
        authors' code (ANCHOR_FACTS.md). ``inf`` always applies it.
    min_valid_fraction : float
        Skip the correction when fewer cells than this share are valid. The
        authors take the median of whatever is there: 0 reproduces that
        (at least one valid cell is always needed).
    """

    max_correction_m: float = AUTHORS_MAX_CORRECTION_M
    min_valid_fraction: float = 0.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        if not (self.max_correction_m > 0):
            raise ConfigError(f"{o}.max_correction_m must be > 0, got {self.max_correction_m}")
        check_range(o, "min_valid_fraction", self.min_valid_fraction, 0.0, 1.0)


class StanceFootBaseline:
    """The paper's correction: snap the map to the stance foot before each cloud update.

    At every call the measurement ``z = foot_z - median map-frame height`` of
    the patch (7.5 cm square in the authors' code) replaces the offset when
    ``|z - offset| < max_correction_m`` (2.5 cm). Same interface as
    :class:`DriftEstimator`.

    Examples
    --------
    >>> b = StanceFootBaseline()
    >>> p = FootPatch(np.zeros(9), np.full(9, 1e-4))
    >>> round(b.update(0.0, "left", np.array([0, 0, 0.01]), True, p).offset_m, 6)
    0.01
    >>> b.update(0.1, "left", np.array([0, 0, 0.05]), False, p).reason
    'correction_too_large'
    """

    def __init__(self, config: StanceFootBaselineConfig | None = None) -> None:
        self.config = config if config is not None else StanceFootBaselineConfig()
        self._checker = _InputChecker(type(self).__name__)
        self.reset()

    def reset(self) -> None:
        """Offset back to 0."""
        self._checker.reset()
        self._offset = 0.0
        self._sigma = 0.0
        self._estimate = DriftEstimate(0.0, 0.0, False, "start")

    @property
    def estimate(self) -> DriftEstimate:
        """The most recent estimate."""
        return self._estimate

    def update(
        self,
        t_s: float,
        stance_side: StanceSide,
        stance_foot_position_odom: npt.ArrayLike,
        touchdown: bool,
        patch: FootPatch | None,
    ) -> DriftEstimate:
        """Apply the authors' rule; arguments as :meth:`DriftEstimator.update`."""
        _, foot_z, _ = self._checker.check(
            t_s, stance_side, stance_foot_position_odom, touchdown, patch
        )
        cfg = self.config
        if patch is None:
            reason, accepted, innov = "no_patch", False, math.nan
        elif patch.n_valid == 0 or patch.valid_fraction < cfg.min_valid_fraction:
            reason, accepted, innov = "invalid_cells", False, math.nan
        else:
            z = foot_z - patch.median_map_frame_m
            innov = z - self._offset
            if abs(innov) < cfg.max_correction_m:
                self._offset = z
                self._sigma = math.sqrt(patch.median_variance_m2)
                reason, accepted = "corrected", True
            else:
                reason, accepted = "correction_too_large", False
        self._estimate = DriftEstimate(self._offset, self._sigma, accepted, reason, innov)
        return self._estimate


# --------------------------------------------------------------------------------------
# Selection and the elevation-map adapter
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriftConfig:
    """Which drift corrector the mapping pipeline runs, and their settings.

    Attributes
    ----------
    method : {"smoother", "stance_foot", "none"}
        ``smoother``: :class:`DriftEstimator`; ``stance_foot``: the paper's
        :class:`StanceFootBaseline`; ``none``: no correction.
    patch_side_m : float
        Side of the square under the foot whose cells form the
        :class:`FootPatch` (m); 7.5 cm in the authors' code.
    smoother, stance_foot : config dataclasses
    """

    method: Literal["smoother", "stance_foot", "none"] = "smoother"
    patch_side_m: float = AUTHORS_PATCH_SIDE_M
    smoother: DriftEstimatorConfig = field(default_factory=DriftEstimatorConfig)
    stance_foot: StanceFootBaselineConfig = field(default_factory=StanceFootBaselineConfig)

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_choice(o, "method", self.method, ("smoother", "stance_foot", "none"))
        check_positive(o, "patch_side_m", self.patch_side_m)


class _NoCorrection:
    """Offset always 0 (``method = "none"``); validates input like the others."""

    def __init__(self) -> None:
        self._checker = _InputChecker("NoCorrection")
        self.reset()

    def reset(self) -> None:
        self._checker.reset()
        self._estimate = DriftEstimate(0.0, 0.0, False, "disabled")

    @property
    def estimate(self) -> DriftEstimate:
        return self._estimate

    def update(
        self,
        t_s: float,
        stance_side: StanceSide,
        stance_foot_position_odom: npt.ArrayLike,
        touchdown: bool,
        patch: FootPatch | None,
    ) -> DriftEstimate:
        self._checker.check(t_s, stance_side, stance_foot_position_odom, touchdown, patch)
        return self._estimate


def make_drift_corrector(config: DriftConfig | None = None) -> DriftCorrector:
    """The corrector selected by ``config.method``.

    >>> type(make_drift_corrector(DriftConfig(method="stance_foot"))).__name__
    'StanceFootBaseline'
    """
    cfg = config if config is not None else DriftConfig()
    if cfg.method == "smoother":
        return DriftEstimator(cfg.smoother)
    if cfg.method == "stance_foot":
        return StanceFootBaseline(cfg.stance_foot)
    return _NoCorrection()


@runtime_checkable
class PatchSampler(Protocol):
    """What :func:`foot_patch_from_map` needs from an elevation map.

    ``cells_in_square(center_xy_m, side_m)`` returns the stored heights (m),
    variances (m^2) and validity flags of the cells whose centres lie in the
    axis-aligned square of side ``side_m`` centred at ``center_xy_m``, as
    three arrays of one shape (empty when the square misses the grid).
    :class:`mapping_service.elevation.ElevationMap` provides it.
    """

    def cells_in_square(
        self, center_xy_m: npt.ArrayLike, side_m: float
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Heights, variances and validity of the cells in the square."""
        ...


def foot_patch_from_map(
    source: PatchSampler,
    foot_xy_m: npt.ArrayLike,
    *,
    side_m: float = AUTHORS_PATCH_SIDE_M,
    map_shift_m: float = 0.0,
) -> FootPatch | None:
    """Build the :class:`FootPatch` under a foot from an elevation map.

    Parameters
    ----------
    source : PatchSampler
        Anything with ``cells_in_square``, e.g.
        :class:`mapping_service.elevation.ElevationMap`.
    foot_xy_m : (2,) or (3,) array_like
        Foot position in the map's xy (m); a z component is ignored.
    side_m : float
        Square side (m), 7.5 cm by default (the authors' value).
    map_shift_m : float
        Total shift already applied to the stored map with
        ``shift_heights`` (m); 0 for a map kept in a fixed frame.

    Returns
    -------
    FootPatch or None
        None when the square misses the map (the correctors then report
        ``"no_patch"``).

    Examples
    --------
    A pipeline that keeps the map in odom, the paper's way::

        patch = foot_patch_from_map(emap, foot[:2], map_shift_m=applied)
        est = corrector.update(t, side, foot, touchdown, patch)
        emap.shift_heights(est.offset_m - applied)
        applied = est.offset_m
        emap.update(frame, state, t)
    """
    xy = np.asarray(foot_xy_m, dtype=np.float64).ravel()
    if xy.shape not in ((2,), (3,)) or not np.all(np.isfinite(xy)):
        raise DriftInputError(f"foot_patch_from_map: foot_xy_m must be finite (2,), got {xy!r}")
    if not (side_m > 0 and math.isfinite(side_m)):
        raise DriftInputError(f"foot_patch_from_map: side_m must be > 0, got {side_m!r}")
    h, v, ok = source.cells_in_square(xy[:2].copy(), float(side_m))
    heights = np.asarray(h, dtype=np.float64)
    if heights.size == 0:
        return None
    return FootPatch(
        heights_m=heights,
        variances_m2=np.asarray(v, dtype=np.float64),
        valid=np.asarray(ok, dtype=bool),
        map_shift_m=map_shift_m,
    )


# --------------------------------------------------------------------------------------
# Closed-loop synthetic drift simulation
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriftScenario:
    """A straight walk over known terrain, seen through a drifting odom frame.

    The robot walks along +x at one step per ``step_period_s``; touchdown k
    puts the stance foot at x = (k + 0.5) ``step_length_m``, alternately
    left and right. At every touchdown the odom drift grows by
    ``drift_per_touchdown_m`` (+ Gaussian noise), and with time by a random
    walk. A forward camera observes every cell between ``crop_near_m`` and
    ``crop_far_m`` ahead of the pelvis at ``cloud_rate_hz`` (heights in odom
    at observation time, plus sensor noise); the cells are Kalman-fused into a
    map after drift correction. The stance foot height in odom is the highest
    true terrain under the foot's square plus the drift plus per-stance
    contact noise.

    Defaults: stance width 0.30 m, T_ss + T_ds = 0.31 + 0.10 s, perception
    30 Hz, crop depth 0.75-2.0 m (ANCHOR_FACTS.md); 2.5 cm cells, 3 mm sensor
    noise, 0.30 m steps.

    Attributes
    ----------
    terrain : {"flat", "steps"}
        ``steps``: platforms ``platform_length_m`` long with heights uniform
        in +- ``platform_height_m``. At the default 1.05 m every other edge
        falls under the middle of a foot (a rough patch).
    hole_step : int or None
        Put a ``hole_depth_m`` deep hole under the back/front half of the foot
        of that touchdown (the foot rests on the rim; 6 of 9 patch cells at
        2.5 cm lie in the hole, so the patch median is the hole's floor).
    premapped : bool
        Start from a map of the whole strip observed at t = 0 (drift 0, sensor
        noise), as after standing still. With ``step_length_m = 0`` (stepping
        in place, elevation_mapping_cupy issue #81) the cells under the feet
        are then never re-observed and the absolute offset is observable.
    apply_mode : {"shift_cloud", "shift_map"}
        Keep the map in a fixed frame and subtract the offset from incoming
        heights, or keep it in odom and shift it in place by the change of
        the offset before each cloud (the paper's way). Both are equivalent.
    """

    n_steps: int = 60
    step_length_m: float = 0.30
    stance_width_m: float = 0.30
    step_period_s: float = 0.41
    cloud_rate_hz: float = 30.0
    resolution_m: float = 0.025
    patch_side_m: float = AUTHORS_PATCH_SIDE_M
    crop_near_m: float = 0.75
    crop_far_m: float = 2.0
    sensor_noise_m: float = 0.003
    drift_per_touchdown_m: float = 0.01
    drift_touchdown_sigma_m: float = 0.0
    drift_time_sigma_m_per_sqrt_s: float = 0.0
    contact_noise_m: float = 0.0
    terrain: Literal["flat", "steps"] = "flat"
    platform_height_m: float = 0.08
    platform_length_m: float = 1.05
    hole_step: int | None = None
    hole_depth_m: float = 0.05
    premapped: bool = False
    apply_mode: Literal["shift_cloud", "shift_map"] = "shift_cloud"
    error_behind_m: float = 0.5
    error_ahead_m: float = 2.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        if isinstance(self.n_steps, bool) or self.n_steps < 1:
            raise ConfigError(f"{o}.n_steps must be >= 1, got {self.n_steps}")
        for name in ("stance_width_m", "step_period_s", "cloud_rate_hz",
                     "resolution_m", "patch_side_m", "crop_far_m", "platform_height_m",
                     "platform_length_m"):
            check_positive(o, name, getattr(self, name))
        for name in ("step_length_m", "crop_near_m", "sensor_noise_m", "drift_touchdown_sigma_m",
                     "drift_time_sigma_m_per_sqrt_s", "contact_noise_m", "hole_depth_m",
                     "error_behind_m", "error_ahead_m"):
            check_nonnegative(o, name, getattr(self, name))
        if self.crop_near_m >= self.crop_far_m:
            raise ConfigError(f"{o}: crop_near_m must be < crop_far_m")
        check_choice(o, "terrain", self.terrain, ("flat", "steps"))
        check_choice(o, "apply_mode", self.apply_mode, ("shift_cloud", "shift_map"))
        if self.hole_step is not None and not 0 <= self.hole_step < self.n_steps:
            raise ConfigError(f"{o}.hole_step must be in [0, n_steps), got {self.hole_step}")


@dataclass(frozen=True)
class DriftSimResult:
    """What :func:`simulate_drift` recorded, one row per touchdown (after the update).

    Attributes
    ----------
    t_s : (n_steps,) touchdown times (s)
    true_offset_m : (n_steps,) true ``z_odom - z_map`` (the accumulated drift, m)
    est_offset_m : (n_steps,) the corrector's offset after that touchdown's first update
    map_error_rms_m : (n_steps,) RMS over the observed cells from ``error_behind_m``
        behind to ``error_ahead_m`` ahead of the pelvis of (corrected map height in
        odom - true terrain height in odom), m; NaN when no cell is observed yet
    accepted : (n_steps,) bool, whether any measurement was accepted during that stance
    estimates : list of every DriftEstimate returned (one per cloud update)
    n_updates : int, number of corrector updates
    """

    t_s: npt.NDArray[np.float64]
    true_offset_m: npt.NDArray[np.float64]
    est_offset_m: npt.NDArray[np.float64]
    map_error_rms_m: npt.NDArray[np.float64]
    accepted: npt.NDArray[np.bool_]
    estimates: list[DriftEstimate]
    n_updates: int

    def offset_rms_m(self, skip: int = 0) -> float:
        """RMS of (estimated - true) offset over touchdowns ``skip:``."""
        e = self.est_offset_m[skip:] - self.true_offset_m[skip:]
        return float(np.sqrt(np.mean(e**2)))

    def map_rms_m(self, skip: int = 0) -> float:
        """RMS of the corrected map height error over touchdowns ``skip:``."""
        e = self.map_error_rms_m[skip:]
        e = e[np.isfinite(e)]
        return float(np.sqrt(np.mean(e**2))) if e.size else math.nan


@dataclass(frozen=True)
class TerrainGrid:
    """True terrain heights on a lattice, for :func:`run_drift_loop`.

    Attributes
    ----------
    x0_m, y0_m : float
        Centre of cell (0, 0) (m); cell (i, j) is centred at
        ``(x0_m + i res, y0_m + j res)``.
    resolution_m : float
    height_m : (nx, ny) float array
        True terrain height at each cell centre (m, world frame).
    """

    x0_m: float
    y0_m: float
    resolution_m: float
    height_m: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        h = np.asarray(self.height_m, dtype=np.float64)
        if h.ndim != 2 or h.size == 0 or not np.all(np.isfinite(h)):
            raise DriftInputError("TerrainGrid.height_m must be a finite, non-empty (nx, ny) array")
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise DriftInputError("TerrainGrid.resolution_m must be > 0")
        h.setflags(write=False)
        object.__setattr__(self, "height_m", h)

    def xs(self) -> npt.NDArray[np.float64]:
        """Cell-centre x of each row (m)."""
        return np.asarray(self.x0_m + self.resolution_m * np.arange(self.height_m.shape[0]),
                          dtype=np.float64)

    def ys(self) -> npt.NDArray[np.float64]:
        """Cell-centre y of each column (m)."""
        return np.asarray(self.y0_m + self.resolution_m * np.arange(self.height_m.shape[1]),
                          dtype=np.float64)

    def index_range(self, lo: float, hi: float, axis: int) -> slice:
        """Cells along ``axis`` with centre in [lo, hi] (tolerant of lattice-aligned bounds)."""
        res = self.resolution_m
        origin = self.x0_m if axis == 0 else self.y0_m
        n = self.height_m.shape[axis]
        eps = 1e-6
        i0 = max(math.ceil((lo - origin) / res - eps), 0)
        i1 = min(math.floor((hi - origin) / res + eps), n - 1)
        return slice(i0, max(i1 + 1, i0))

    def square(self, cx: float, cy: float, side: float) -> tuple[slice, slice]:
        """Index ranges of the cells whose centres lie in the square."""
        return (self.index_range(cx - side / 2, cx + side / 2, 0),
                self.index_range(cy - side / 2, cy + side / 2, 1))


@dataclass(frozen=True)
class WalkEvent:
    """One cloud update of a walk, for :func:`run_drift_loop`.

    Attributes
    ----------
    t_s : float
    stance_side : {"left", "right"}
    foot_position_odom : (3,) array
        Stance foot contact point as the (drifting) estimator reports it (m).
    touchdown : bool
        First event of a stance phase.
    drift_z_m : float
        True ``z_odom - z_world`` at this time (m): corrupts the cloud heights.
    pelvis_x_m : float
        World x of the pelvis; the camera sees cells from ``crop_near_m`` to
        ``crop_far_m`` ahead of it (walking along +x).
    """

    t_s: float
    stance_side: StanceSide
    foot_position_odom: npt.NDArray[np.float64]
    touchdown: bool
    drift_z_m: float
    pelvis_x_m: float


def _fuse(h: npt.NDArray[np.float64], v: npt.NDArray[np.float64],
          z: npt.NDArray[np.float64], r: float) -> None:
    """Scalar Kalman update of cells (h, v) in place with measurements z of variance r."""
    new = np.isnan(h)
    h[new] = z[new]
    v[new] = r
    old = ~new
    k = v[old] / (v[old] + r)
    h[old] += k * (z[old] - h[old])
    v[old] *= 1.0 - k


def run_drift_loop(
    corrector: DriftCorrector,
    terrain: TerrainGrid,
    events: Iterable[WalkEvent],
    *,
    rng: np.random.Generator,
    crop_near_m: float = 0.75,
    crop_far_m: float = 2.0,
    sensor_noise_m: float = 0.003,
    patch_side_m: float = AUTHORS_PATCH_SIDE_M,
    premapped: bool = False,
    apply_mode: Literal["shift_cloud", "shift_map"] = "shift_cloud",
    error_behind_m: float = 0.5,
    error_ahead_m: float = 2.0,
    on_update: Callable[[], None] | None = None,
) -> DriftSimResult:
    """Run ``corrector`` in closed loop with a simulated map over a walk.

    Per event: build the :class:`FootPatch` under the stance foot from the
    map, call ``corrector.update``, apply the offset (``apply_mode``, see
    :class:`DriftScenario`), record the map error at touchdowns, then fuse the
    camera band: true terrain + ``drift_z_m`` + sensor noise, converted to the
    map frame. Only vertical drift is simulated (cells are looked up at true xy).

    Parameters
    ----------
    corrector : DriftCorrector
        Reset first.
    terrain : TerrainGrid
        Ground truth; the map uses the same lattice.
    events : iterable of WalkEvent
        In time order.
    rng : numpy.random.Generator
        Sensor noise.
    on_update : callable, optional
        Called just before each ``corrector.update`` (for instrumentation).

    Returns
    -------
    DriftSimResult
    """
    check_choice("run_drift_loop", "apply_mode", apply_mode, ("shift_cloud", "shift_map"))
    corrector.reset()
    truth = terrain.height_m
    nx = truth.shape[0]
    h = np.full(truth.shape, np.nan)
    v = np.full(truth.shape, np.nan)
    r_sensor = max(sensor_noise_m, 1e-4) ** 2
    if premapped:
        _fuse(h, v, truth + sensor_noise_m * rng.normal(size=truth.shape), r_sensor)
    shift_map = apply_mode == "shift_map"
    applied = 0.0  # shift applied to the stored map (shift_map mode)
    rows: dict[str, list[float]] = {k: [] for k in ("t", "true", "est", "map")}
    accepted_phase: list[bool] = []
    estimates: list[DriftEstimate] = []
    for ev in events:
        fx, fy = float(ev.foot_position_odom[0]), float(ev.foot_position_odom[1])
        sx, sy = terrain.square(fx, fy, patch_side_m)
        patch: FootPatch | None = None
        if sx.stop > sx.start and sy.stop > sy.start:
            patch = FootPatch(h[sx, sy].copy(), v[sx, sy].copy(),
                              map_shift_m=applied if shift_map else 0.0)
        if on_update is not None:
            on_update()
        est = corrector.update(ev.t_s, ev.stance_side, ev.foot_position_odom, ev.touchdown, patch)
        estimates.append(est)
        if ev.touchdown or not accepted_phase:
            accepted_phase.append(False)
        accepted_phase[-1] |= est.accepted
        if shift_map:
            h += est.offset_m - applied
            applied = est.offset_m
        if ev.touchdown:
            # The map as the planner would use it now, in odom, against the truth in odom.
            bx = terrain.index_range(ev.pelvis_x_m - error_behind_m,
                                     ev.pelvis_x_m + error_ahead_m, 0)
            in_odom = h[bx] + (0.0 if shift_map else est.offset_m)
            err = in_odom - (truth[bx] + ev.drift_z_m)
            err = err[np.isfinite(err)]
            rows["t"].append(ev.t_s)
            rows["true"].append(ev.drift_z_m)
            rows["est"].append(est.offset_m)
            rows["map"].append(float(np.sqrt(np.mean(err**2))) if err.size else math.nan)
        band = terrain.index_range(ev.pelvis_x_m + crop_near_m, ev.pelvis_x_m + crop_far_m, 0)
        if band.stop > band.start and band.start < nx:
            seen = truth[band]
            z = seen + ev.drift_z_m + sensor_noise_m * rng.normal(size=seen.shape)
            _fuse(h[band], v[band], z if shift_map else z - est.offset_m, r_sensor)
    return DriftSimResult(
        t_s=np.array(rows["t"]),
        true_offset_m=np.array(rows["true"]),
        est_offset_m=np.array(rows["est"]),
        map_error_rms_m=np.array(rows["map"]),
        accepted=np.array(accepted_phase, dtype=bool),
        estimates=estimates,
        n_updates=len(estimates),
    )


def _scenario_terrain(sc: DriftScenario, rng: np.random.Generator) -> TerrainGrid:
    res = sc.resolution_m
    length = sc.n_steps * sc.step_length_m + sc.crop_far_m + 1.0
    nx = int(math.ceil((length + 1.0) / res)) + 1
    half_w = sc.stance_width_m / 2 + sc.patch_side_m + 0.1
    ny = 2 * int(math.ceil(half_w / res)) + 1
    x0, y0 = -1.0, -res * (ny // 2)
    xs = x0 + res * np.arange(nx)
    ys = y0 + res * np.arange(ny)
    h = np.zeros((nx, ny))
    if sc.terrain == "steps":
        platform = np.floor(xs / sc.platform_length_m + 1e-9).astype(int)
        heights = rng.uniform(-sc.platform_height_m, sc.platform_height_m,
                              platform.max() - platform.min() + 1)
        h += heights[platform - platform.min()][:, None]
    if sc.hole_step is not None:
        k = sc.hole_step
        fx = (k + 0.5) * sc.step_length_m
        fy = sc.stance_width_m / 2 * (1 if k % 2 == 0 else -1)
        eps = 1e-6 * res
        in_x = (xs >= fx - eps) & (xs <= fx + 0.1)
        in_y = np.abs(ys - fy) <= 0.1
        h[np.ix_(in_x, in_y)] -= sc.hole_depth_m
    return TerrainGrid(x0, y0, res, h)


def _scenario_events(sc: DriftScenario, terrain: TerrainGrid,
                     rng: np.random.Generator) -> Iterator[WalkEvent]:
    speed = sc.step_length_m / sc.step_period_s
    n_clouds = int(math.floor(sc.n_steps * sc.step_period_s * sc.cloud_rate_hz + 1e-9))
    drift = 0.0
    phase = -1
    t_prev = 0.0
    contact = 0.0
    for i in range(n_clouds):
        t = i / sc.cloud_rate_hz
        k = min(int(math.floor(t / sc.step_period_s + 1e-9)), sc.n_steps - 1)
        if sc.drift_time_sigma_m_per_sqrt_s > 0 and t > t_prev:
            drift += sc.drift_time_sigma_m_per_sqrt_s * math.sqrt(t - t_prev) * rng.normal()
        t_prev = t
        touchdown = k != phase
        if touchdown:
            phase = k
            if k > 0:
                drift += sc.drift_per_touchdown_m + sc.drift_touchdown_sigma_m * rng.normal()
            contact = sc.contact_noise_m * rng.normal()
        side: StanceSide = "left" if k % 2 == 0 else "right"
        fx = (k + 0.5) * sc.step_length_m
        fy = sc.stance_width_m / 2 * (1 if side == "left" else -1)
        sx, sy = terrain.square(fx, fy, sc.patch_side_m)
        # The foot rests on the highest ground under it (on a hole's rim, not its floor).
        foot_z = float(terrain.height_m[sx, sy].max()) + drift + contact
        yield WalkEvent(t, side, np.array([fx, fy, foot_z]), touchdown, drift, speed * t)


def simulate_drift(
    corrector: DriftCorrector,
    scenario: DriftScenario | None = None,
    *,
    rng: np.random.Generator,
    on_update: Callable[[], None] | None = None,
) -> DriftSimResult:
    """Run ``corrector`` in closed loop on the synthetic walk of ``scenario``.

    Per cloud update (at ``cloud_rate_hz``): advance the drift, call
    ``corrector.update`` with the stance foot and its :class:`FootPatch`,
    apply the returned offset, then fuse the camera band into the map
    (:func:`run_drift_loop`).

    Parameters
    ----------
    corrector : DriftCorrector
        Reset first.
    scenario : DriftScenario, optional
    rng : numpy.random.Generator
        Source of terrain, drift, contact and sensor noise.
    on_update : callable, optional
        Called just before each ``corrector.update`` (for instrumentation).

    Returns
    -------
    DriftSimResult

    Examples
    --------
    >>> r = simulate_drift(StanceFootBaseline(), DriftScenario(n_steps=20),
    ...                    rng=np.random.default_rng(0))
    >>> r.t_s.shape, bool(r.map_rms_m(skip=5) < 0.01)
    ((20,), True)
    """
    sc = scenario if scenario is not None else DriftScenario()
    terrain = _scenario_terrain(sc, rng)
    events = _scenario_events(sc, terrain, rng)
    return run_drift_loop(
        corrector, terrain, events, rng=rng, crop_near_m=sc.crop_near_m,
        crop_far_m=sc.crop_far_m, sensor_noise_m=sc.sensor_noise_m,
        patch_side_m=sc.patch_side_m, premapped=sc.premapped, apply_mode=sc.apply_mode,
        error_behind_m=sc.error_behind_m, error_ahead_m=sc.error_ahead_m, on_update=on_update,
    )
