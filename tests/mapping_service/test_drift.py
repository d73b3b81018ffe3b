"""Unit tests of mapping_service.drift: FootPatch, gating, the smoother against a Kalman
filter written out in NumPy, the authors' baseline rule, config and input validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError
from mapping_service.drift import (
    DriftConfig,
    DriftCorrector,
    DriftEstimator,
    DriftEstimatorConfig,
    DriftInputError,
    FootPatch,
    PatchSampler,
    StanceFootBaseline,
    StanceFootBaselineConfig,
    foot_patch_from_map,
    make_drift_corrector,
)

FLAT_VAR = 1e-6  # m^2, a well-observed cell


def flat_patch(h: float = 0.0, n: int = 9, var: float = FLAT_VAR, shift: float = 0.0) -> FootPatch:
    return FootPatch(np.full(n, h), np.full(n, var), map_shift_m=shift)


def foot(z: float) -> np.ndarray:
    return np.array([0.1, 0.15, z])


# ---------------------------------------------------------------- FootPatch


def test_footpatch_statistics_match_numpy():
    rng = np.random.default_rng(0)
    h = rng.normal(0.1, 0.01, size=(3, 3))
    v = rng.uniform(1e-5, 1e-4, size=(3, 3))
    valid = np.ones((3, 3), bool)
    valid[0, 1] = False
    h[2, 2] = np.nan  # invalid by value
    p = FootPatch(h, v, valid=valid)
    ok = valid & np.isfinite(h)
    assert p.n_cells == 9 and p.n_valid == 7
    assert p.median_height_m == pytest.approx(np.median(h[ok]), abs=1e-15)
    assert p.median_variance_m2 == pytest.approx(np.median(v[ok]), abs=1e-18)
    q25, q75 = np.percentile(h[ok], [25, 75])
    assert p.spread_m == pytest.approx((q75 - q25) / 1.349, rel=1e-12)
    assert p.valid_fraction == pytest.approx(7 / 9)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 8, 9, 16, 25])
def test_footpatch_median_and_spread_match_numpy_for_any_size(n):
    rng = np.random.default_rng(n)
    h, v = rng.normal(0, 0.02, n), rng.uniform(1e-6, 1e-3, n)
    p = FootPatch(h, v)
    assert p.median_height_m == pytest.approx(np.median(h), abs=1e-15)
    assert p.median_variance_m2 == pytest.approx(np.median(v), abs=1e-18)
    iqr = np.percentile(h, 75) - np.percentile(h, 25)
    assert p.spread_m == pytest.approx(iqr / 1.349, abs=1e-15)


def test_footpatch_half_over_hole_has_spread_of_the_hole():
    # 6 of 9 cells 5 cm lower: the median is the hole floor, the IQR is the hole depth.
    h = np.zeros((3, 3))
    h[:, 1:] = -0.05
    p = FootPatch(h, np.full((3, 3), FLAT_VAR))
    assert p.median_height_m == pytest.approx(-0.05)
    assert p.spread_m == pytest.approx(0.05 / 1.349)


def test_footpatch_map_shift_moves_map_frame_median():
    p = flat_patch(0.30, shift=0.02)
    assert p.median_map_frame_m == pytest.approx(0.28)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"heights_m": np.zeros(0), "variances_m2": np.zeros(0)},
        {"heights_m": np.zeros(4), "variances_m2": np.zeros(3)},
        {"heights_m": np.zeros(4), "variances_m2": np.zeros(4), "valid": np.ones(3, bool)},
        {"heights_m": np.zeros(4), "variances_m2": np.zeros(4), "valid": np.ones(4)},
        {"heights_m": np.zeros(4), "variances_m2": np.zeros(4), "map_shift_m": math.nan},
    ],
)
def test_footpatch_rejects_malformed(kwargs):
    with pytest.raises(DriftInputError):
        FootPatch(**kwargs)


def test_footpatch_all_invalid():
    p = FootPatch(np.full(4, np.nan), np.full(4, 1e-4))
    assert p.n_valid == 0 and math.isnan(p.median_height_m)


# ---------------------------------------------------------------- sign convention


@pytest.mark.parametrize("make", [DriftEstimator, StanceFootBaseline])
def test_sign_convention_foot_above_map_is_positive_offset(make):
    c = make()
    c.update(0.0, "left", foot(0.0), True, flat_patch(0.0))
    r = c.update(0.41, "right", foot(0.22), True, flat_patch(0.20))
    # odom reads 2 cm higher than the map: offset (z_odom - z_map) is positive and
    # adding it to the map height brings the map toward the foot.
    assert r.accepted and r.offset_m > 0.005
    assert abs(0.20 + r.offset_m - 0.22) < abs(0.20 - 0.22)


@pytest.mark.parametrize("make", [DriftEstimator, StanceFootBaseline])
def test_map_shift_is_removed_before_the_measurement(make):
    a, b = make(), make()
    for c, shift in ((a, 0.0), (b, 0.013)):
        c.update(0.0, "left", foot(0.0), True, flat_patch(0.0 + shift, shift=shift))
        r = c.update(0.41, "right", foot(0.02), True, flat_patch(0.0 + shift, shift=shift))
    assert r.offset_m == pytest.approx(a.estimate.offset_m, abs=1e-12)


# ---------------------------------------------------------------- the smoother vs a KF


class NumpyKalman:
    """Independent reference: the same linear-Gaussian model as a plain Kalman filter.

    State (offset, bias per touchdown); transition over n touchdowns and dt seconds
    F = [[1, n], [0, 1]], Q = diag(n s_i^2 + q dt + s_b^2 sum_{i<n} i^2, n s_b^2).
    """

    def __init__(self, cfg: DriftEstimatorConfig) -> None:
        self.cfg = cfg
        self.x = np.zeros(2)
        self.P = np.diag([cfg.initial_offset_sigma_m**2, cfg.initial_bias_sigma_m**2])
        if not cfg.estimate_impact_bias:
            self.P[1, 1] = 0.0

    def predict(self, n: int, dt: float) -> None:
        c = self.cfg
        qx = n * c.impact_sigma_m**2 + c.time_walk_sigma_m_per_sqrt_s**2 * dt
        qb = 0.0
        if c.estimate_impact_bias:
            qb = n * c.bias_walk_sigma_m**2
            qx += c.bias_walk_sigma_m**2 * sum(i * i for i in range(n))
        F = np.array([[1.0, float(n)], [0.0, 1.0]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + np.diag([qx, qb])

    def correct(self, z: float, r: float) -> None:
        H = np.array([1.0, 0.0])
        S = H @ self.P @ H + r
        K = self.P @ H / S
        self.x = self.x + K * (z - H @ self.x)
        self.P = self.P - np.outer(K, H @ self.P)


@pytest.mark.parametrize("bias", [True, False])
def test_smoother_equals_kalman_filter_without_robust_kernel(bias):
    """Linear model + Gaussian noise: the smoother's newest marginal is the KF posterior,
    including across gated stance phases (n = 2, 3 touchdowns) and marginalisation."""
    cfg = DriftEstimatorConfig(
        robust_kernel="none", estimate_impact_bias=bias, lag_s=1.0, max_patch_spread_m=0.03
    )
    est, kf = DriftEstimator(cfg), NumpyKalman(cfg)
    rng = np.random.default_rng(7)
    t, last_t, pending = 0.0, 0.0, 0
    side = "left"
    est.update(t, side, foot(0.0), True, None)  # creates x_0 at t = 0
    for k in range(1, 40):
        t = 0.41 * k + rng.uniform(0.0, 0.05)
        side = "right" if side == "left" else "left"
        pending += 1
        gated = k % 7 in (3, 4)
        var = rng.uniform(1e-6, 4e-4)
        h = rng.normal(0, 0.02)
        z = 0.01 * k + rng.normal(0, 0.01)
        patch = FootPatch(np.full(9, h), np.full(9, var)) if not gated else None
        r = est.update(t, side, foot(h + z), True, patch)
        if gated:
            assert not r.accepted and r.reason == "no_patch"
            continue
        kf.predict(pending, t - last_t)
        kf.correct(z, cfg.contact_sigma_m**2 + var)
        pending, last_t = 0, t
        assert r.accepted
        assert r.offset_m == pytest.approx(kf.x[0], abs=1e-9)
        assert r.sigma_m == pytest.approx(math.sqrt(kf.P[0, 0]), rel=1e-6)
        if bias:
            assert est.impact_bias_m == pytest.approx(kf.x[1], abs=1e-9)


def test_prediction_between_measurements_uses_bias_and_grows_sigma():
    cfg = DriftEstimatorConfig(robust_kernel="none")
    est, kf = DriftEstimator(cfg), NumpyKalman(cfg)
    est.update(0.0, "left", foot(0.0), True, None)
    last_t = 0.0
    for k in range(1, 8):  # 1 cm per touchdown, measured exactly
        t = 0.41 * k
        est.update(t, "right" if k % 2 else "left", foot(0.01 * k), True, flat_patch())
        kf.predict(1, t - last_t)
        kf.correct(0.01 * k, cfg.contact_sigma_m**2 + FLAT_VAR)
        last_t = t
    # Two touchdowns without a usable patch: the estimate follows the learnt bias.
    r1 = est.update(0.41 * 8, "right", foot(0.08), True, None)
    r2 = est.update(0.41 * 9, "left", foot(0.09), True, None)
    kf.predict(2, 0.41 * 9 - last_t)
    assert r2.offset_m == pytest.approx(kf.x[0], abs=1e-9)
    assert r2.sigma_m == pytest.approx(math.sqrt(kf.P[0, 0]), rel=1e-6)
    assert r2.offset_m > r1.offset_m > 0.07 and r2.sigma_m > r1.sigma_m


def test_one_measurement_per_stance_phase():
    est = DriftEstimator()
    est.update(0.0, "left", foot(0.0), True, flat_patch())
    r = est.update(0.41, "right", foot(0.01), True, flat_patch())
    again = est.update(0.45, "right", foot(0.01), False, flat_patch())
    assert r.accepted and not again.accepted and again.reason == "phase_measured"
    assert again.offset_m == pytest.approx(r.offset_m)
    assert again.sigma_m > r.sigma_m  # time random walk since the measurement
    # A change of stance side without the flag still starts a new phase.
    nxt = est.update(0.82, "left", foot(0.02), False, flat_patch())
    assert nxt.accepted


# ---------------------------------------------------------------- gating and robustness


def test_gates_name_their_reason():
    cfg = DriftEstimatorConfig()
    cases = {
        "no_patch": None,
        "invalid_cells": FootPatch(np.r_[np.zeros(4), np.full(5, np.nan)], np.full(9, 1e-6)),
        "uncertain_cells": flat_patch(var=(cfg.max_cell_sigma_m * 1.1) ** 2),
        "rough_patch": FootPatch(np.r_[np.zeros(4), np.full(5, -0.08)], np.full(9, 1e-6)),
    }
    for reason, patch in cases.items():
        est = DriftEstimator(cfg)
        r = est.update(0.0, "left", foot(0.03), True, patch)
        assert (r.accepted, r.reason) == (False, reason)
        assert r.offset_m == 0.0 and math.isnan(r.innovation_m)


def test_uncertain_but_allowed_cells_weigh_less():
    """Larger cell variance -> smaller step toward the measurement (matches the KF gain)."""
    steps = []
    for var in (1e-6, 4e-4):
        est = DriftEstimator(DriftEstimatorConfig(robust_kernel="none"))
        est.update(0.0, "left", foot(0.0), True, flat_patch())
        steps.append(est.update(0.41, "right", foot(0.02), True, flat_patch(var=var)).offset_m)
    assert 0 < steps[1] < steps[0]


def _open_loop_run(cfg: DriftEstimatorConfig, wrong_at: int | None, wrong_m: float) -> np.ndarray:
    """1 cm drift per touchdown on a fixed flat map; one stance optionally reads wrong."""
    est = DriftEstimator(cfg)
    out = []
    rng = np.random.default_rng(11)
    for k in range(30):
        z = 0.01 * k + rng.normal(0, 0.003)
        if k == wrong_at:
            z += wrong_m
        out.append(est.update(0.41 * k, "left" if k % 2 == 0 else "right", foot(z), True,
                              flat_patch()).offset_m)
    return np.array(out)


def test_cauchy_kernel_limits_one_grass_measurement():
    """Foot 5 cm below a flat, confident map top (grass): the estimate moves < 5 mm,
    while the same measurement without a kernel moves it at least 3x more."""
    cfg = DriftEstimatorConfig()
    assert cfg.robust_kernel == "cauchy"
    move = np.abs(_open_loop_run(cfg, 15, -0.05) - _open_loop_run(cfg, None, 0.0)).max()
    plain = DriftEstimatorConfig(robust_kernel="none")
    move_plain = np.abs(_open_loop_run(plain, 15, -0.05) - _open_loop_run(plain, None, 0.0)).max()
    assert move < 0.005
    assert move_plain > 3 * move


def test_huber_kernel_bounds_but_does_not_reject():
    """Huber's influence is bounded, not redescending: it moves less than no kernel,
    more than Cauchy."""
    moves = {}
    for kernel, k in (("none", 1.0), ("huber", 1.345), ("cauchy", 1.0)):
        cfg = DriftEstimatorConfig(robust_kernel=kernel, robust_k=k)
        wrong, clean = _open_loop_run(cfg, 15, -0.05), _open_loop_run(cfg, None, 0.0)
        moves[kernel] = np.abs(wrong - clean).max()
    assert moves["cauchy"] < moves["huber"] < moves["none"]


# ---------------------------------------------------------------- baseline


def test_baseline_applies_authors_rule_below_25_mm():
    b = StanceFootBaseline()
    p = flat_patch(0.10)
    seq = [(0.12, True, 0.02), (0.125, True, 0.025), (0.16, False, 0.025), (0.149, True, 0.049)]
    for i, (fz, ok, expect) in enumerate(seq):
        r = b.update(0.1 * i, "left", foot(fz), False, p)
        assert r.accepted is ok
        assert r.offset_m == pytest.approx(expect, abs=1e-12)
    assert b.update(1.0, "left", foot(0.2), False, None).reason == "no_patch"


def test_baseline_median_ignores_invalid_cells():
    b = StanceFootBaseline()
    h = np.array([0.0, 0.0, 0.0, np.nan, 0.5])
    r = b.update(0.0, "left", foot(0.01), True, FootPatch(h, np.full(5, 1e-4)))
    assert r.accepted and r.offset_m == pytest.approx(0.01 - np.median([0.0, 0.0, 0.0, 0.5]))


def test_baseline_unbounded_rule_always_snaps():
    b = StanceFootBaseline(StanceFootBaselineConfig(max_correction_m=math.inf))
    r = b.update(0.0, "left", foot(0.30), True, flat_patch(0.0))
    assert r.accepted and r.offset_m == pytest.approx(0.30)


# ---------------------------------------------------------------- interface, config, inputs


def test_factory_and_protocol():
    for method, cls in (("smoother", DriftEstimator), ("stance_foot", StanceFootBaseline)):
        c = make_drift_corrector(DriftConfig(method=method))
        assert isinstance(c, cls) and isinstance(c, DriftCorrector)
    none = make_drift_corrector(DriftConfig(method="none"))
    assert isinstance(none, DriftCorrector)
    assert none.update(0.0, "left", foot(0.5), True, flat_patch()).offset_m == 0.0


def test_config_loader_and_validation():
    cfg = from_mapping(DriftConfig, {"method": "stance_foot",
                                     "smoother": {"lag_s": 1.5, "robust_kernel": "huber"}})
    assert cfg.smoother.lag_s == 1.5 and cfg.method == "stance_foot"
    with pytest.raises(ConfigError, match="valid keys"):
        from_mapping(DriftEstimatorConfig, {"lag": 1.0})
    for bad in ({"lag_s": 0.0}, {"robust_kernel": "tukey"}, {"min_valid_fraction": 1.5},
                {"impact_sigma_m": 0.0, "time_walk_sigma_m_per_sqrt_s": 0.0},
                {"max_iterations": 0}):
        with pytest.raises(ConfigError):
            from_mapping(DriftEstimatorConfig, bad)
    with pytest.raises(ConfigError):
        StanceFootBaselineConfig(max_correction_m=0.0)
    with pytest.raises(ConfigError):
        DriftConfig(method="kalman")  # type: ignore[arg-type]


@pytest.mark.parametrize("make", [DriftEstimator, StanceFootBaseline])
def test_bad_inputs_raise(make):
    c = make()
    c.update(1.0, "left", foot(0.0), True, flat_patch())
    with pytest.raises(DriftInputError, match="backwards"):
        c.update(0.5, "left", foot(0.0), False, flat_patch())
    with pytest.raises(DriftInputError, match="finite"):
        c.update(math.nan, "left", foot(0.0), False, flat_patch())
    with pytest.raises(DriftInputError, match="stance_side"):
        c.update(2.0, "middle", foot(0.0), False, flat_patch())  # type: ignore[arg-type]
    with pytest.raises(DriftInputError, match=r"\(3,\)"):
        c.update(2.0, "left", np.array([0.0, math.nan, 0.0]), False, flat_patch())
    with pytest.raises(DriftInputError, match=r"\(3,\)"):
        c.update(2.0, "left", np.zeros(2), False, flat_patch())
    with pytest.raises(DriftInputError, match="bool"):
        c.update(2.0, "left", foot(0.0), 1, flat_patch())  # type: ignore[arg-type]
    with pytest.raises(DriftInputError, match="FootPatch"):
        c.update(2.0, "left", foot(0.0), False, np.zeros(9))  # type: ignore[arg-type]


@pytest.mark.parametrize("make", [DriftEstimator, StanceFootBaseline])
def test_reset_returns_to_zero(make):
    c = make()
    c.update(0.0, "left", foot(0.0), True, flat_patch())
    c.update(0.41, "right", foot(0.02), True, flat_patch())
    c.reset()
    assert c.estimate.offset_m == 0.0
    r = c.update(0.0, "left", foot(0.0), True, flat_patch())  # time may restart after reset
    assert r.offset_m == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------- adapter


class GridSampler:
    """A brute-force reference map: cells with centres on a 2.5 cm lattice."""

    def __init__(self) -> None:
        self.res = 0.025
        rng = np.random.default_rng(5)
        self.h = rng.normal(0, 0.01, (40, 40))
        self.v = rng.uniform(1e-6, 1e-4, (40, 40))
        self.ok = rng.uniform(size=(40, 40)) > 0.1

    def cells_in_square(self, center_xy_m, side_m):
        c = (np.arange(40) + 0.5) * self.res
        ix = np.flatnonzero(np.abs(c - center_xy_m[0]) <= side_m / 2)
        iy = np.flatnonzero(np.abs(c - center_xy_m[1]) <= side_m / 2)
        sel = np.ix_(ix, iy)
        return self.h[sel], self.v[sel], self.ok[sel]


def test_foot_patch_from_map_uses_the_sampler():
    m = GridSampler()
    p = foot_patch_from_map(m, np.array([0.5125, 0.4625, 0.3]), map_shift_m=0.01)
    # centre cell (20, 18); the 7.5 cm square holds 3 x 3 cells
    sel = (slice(19, 22), slice(17, 20))
    ok = m.ok[sel]
    assert p.n_cells == 9 and p.n_valid == int(ok.sum())
    assert p.median_height_m == pytest.approx(np.median(m.h[sel][ok]))
    assert p.map_shift_m == 0.01
    assert foot_patch_from_map(m, np.array([5.0, 5.0])) is None  # off the map
    with pytest.raises(DriftInputError):
        foot_patch_from_map(m, np.array([math.nan, 0.0]))
    with pytest.raises(DriftInputError):
        foot_patch_from_map(m, np.zeros(2), side_m=0.0)


def test_adapter_with_the_real_elevation_map():
    """mapping_service.elevation.ElevationMap satisfies PatchSampler; an unobserved map
    gives a patch of 3 x 3 invalid cells at 2.5 cm, and the smoother gates it."""
    elevation = pytest.importorskip("mapping_service.elevation")
    emap = elevation.ElevationMap(elevation.ElevationMapConfig(length_m=1.0, resolution_m=0.025))
    assert isinstance(emap, PatchSampler)
    p = foot_patch_from_map(emap, np.array([0.0125, 0.0125, 0.3]))
    assert p is not None and p.n_cells == 9 and p.n_valid == 0
    r = DriftEstimator().update(0.0, "left", foot(0.0), True, p)
    assert (r.accepted, r.reason) == (False, "invalid_cells")
    assert foot_patch_from_map(emap, np.array([10.0, 10.0])) is None


def _jump_run(c: DriftCorrector, jump_m: float, at: int = 15, n: int = 40) -> np.ndarray:
    """Estimate minus truth when the drift jumps by ``jump_m`` for good at touchdown ``at``."""
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        truth = 0.01 * k + (jump_m if k >= at else 0.0)
        z = truth + rng.normal(0, 0.003)
        r = c.update(0.41 * k, "left" if k % 2 == 0 else "right", foot(z), True, flat_patch())
        out.append(r.offset_m - truth)
    return np.array(out)


def test_smoother_follows_a_persistent_5_cm_jump_the_authors_rule_locks_out():
    """The Cauchy kernel distrusts one 5 cm disagreement, but consistent ones win within
    a few steps; the 2.5 cm gate of the authors' rule never accepts again."""
    err = _jump_run(DriftEstimator(), 0.05)
    assert abs(err[15]) > 0.03  # the first step after the jump is mostly rejected
    assert np.all(np.abs(err[20:]) < 0.01)
    base = _jump_run(StanceFootBaseline(), 0.05)
    assert np.all(base[16:] < -0.05)
