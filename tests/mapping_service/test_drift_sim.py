"""Closed-loop synthetic drift tests of mapping_service.drift (the issue's Show list).

The reference is the simulation's ground truth: the true terrain, the true drift that
corrupts every odom height, and therefore the true height of each map cell in odom.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping_service.drift import (
    DriftConfig,
    DriftEstimator,
    DriftEstimatorConfig,
    DriftScenario,
    StanceFootBaseline,
    StanceFootBaselineConfig,
    make_drift_corrector,
    simulate_drift,
)

SKIP = 5  # touchdowns before the first foot lands on observed cells settle


def run(corrector, seed=0, **scenario):
    return simulate_drift(corrector, DriftScenario(**scenario), rng=np.random.default_rng(seed))


def test_simulation_truth_is_consistent():
    """Without correction the map under and behind the robot reads low by the drift
    accumulated since it was observed (the paper's failure), and nothing is accepted."""
    r = run(make_drift_corrector(DriftConfig(method="none")))
    assert r.t_s.shape == (60,) and r.n_updates == len(r.estimates)
    np.testing.assert_allclose(r.true_offset_m, 0.01 * np.arange(60), atol=1e-12)
    assert not r.accepted.any()
    # The camera sees 0.75-2.0 m ahead, i.e. 2.5-6.7 steps ahead: cells under the
    # foot are 2.5-6.7 cm low with 1 cm per step of drift.
    assert 0.02 < r.map_rms_m(SKIP) < 0.07


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_cm_per_touchdown_keeps_map_error_under_1_cm(seed):
    r = run(DriftEstimator(), seed=seed, n_steps=60, drift_per_touchdown_m=0.01)
    assert r.accepted[SKIP:].mean() > 0.9
    assert r.map_rms_m(SKIP) < 0.01
    assert r.offset_rms_m(SKIP) < 0.01
    # the learnt mean drift per touchdown approaches the injected 1 cm
    est = DriftEstimator()
    run(est, seed=seed)
    assert est.impact_bias_m == pytest.approx(0.01, abs=0.002)


def test_one_cm_per_touchdown_on_steps_terrain():
    """Platforms +-8 cm: edges under the foot are gated as rough, the error stays < 1 cm."""
    r = run(DriftEstimator(), seed=4, terrain="steps")
    est_reasons = {e.reason for e in r.estimates}
    assert "rough_patch" in est_reasons
    assert r.map_rms_m(SKIP) < 0.01


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_two_cm_contact_noise_smoother_twice_better_than_baseline(seed):
    noisy = {"contact_noise_m": 0.02, "seed": seed}
    smoother = run(DriftEstimator(DriftEstimatorConfig(contact_sigma_m=0.02)), **noisy)
    authors = run(StanceFootBaseline(), **noisy)
    always = run(StanceFootBaseline(StanceFootBaselineConfig(max_correction_m=math.inf)), **noisy)
    assert 2 * smoother.map_rms_m(SKIP) < authors.map_rms_m(SKIP)
    assert 2 * smoother.offset_rms_m(SKIP) < authors.offset_rms_m(SKIP)
    # also against the rule without its 2.5 cm gate (which otherwise locks out)
    assert 2 * smoother.map_rms_m(SKIP) < always.map_rms_m(SKIP)


@pytest.mark.parametrize("seed", [0, 1])
def test_two_cm_contact_noise_stepping_in_place(seed):
    """Trotting in place on a premapped patch (elevation_mapping_cupy #81): the cells
    under the feet are never re-observed, so the absolute offset is observable."""
    noisy = {"contact_noise_m": 0.02, "seed": seed, "step_length_m": 0.0, "premapped": True}
    smoother = run(DriftEstimator(DriftEstimatorConfig(contact_sigma_m=0.02)), **noisy)
    always = run(StanceFootBaseline(StanceFootBaselineConfig(max_correction_m=math.inf)), **noisy)
    assert smoother.offset_rms_m(SKIP) < 0.015
    assert 1.5 * smoother.offset_rms_m(SKIP) < always.offset_rms_m(SKIP)


@pytest.mark.parametrize("hole_step", [20, 21])
@pytest.mark.parametrize("spread_gate_m", [0.03, math.inf])
def test_foot_half_over_a_5_cm_hole_moves_estimate_under_5_mm(hole_step, spread_gate_m):
    """With the rough-patch gate (default) or without it (then the patch spread inflates
    the measurement variance and the Cauchy kernel does the rest)."""
    cfg = DriftEstimatorConfig(max_patch_spread_m=spread_gate_m)
    clean = run(DriftEstimator(cfg), seed=3)
    holed = run(DriftEstimator(cfg), seed=3, hole_step=hole_step)
    a = np.array([e.offset_m for e in clean.estimates])
    b = np.array([e.offset_m for e in holed.estimates])
    assert np.abs(a - b).max() < 0.005
    # the hole really is under the foot: that stance's measurement is off by ~5 cm or gated
    calls = round(0.41 * 30)
    stance = holed.estimates[hole_step * calls - 2 : (hole_step + 1) * calls]
    if math.isinf(spread_gate_m):
        assert any(abs(e.innovation_m) > 0.03 for e in stance if e.accepted)
    else:
        assert any(e.reason == "rough_patch" for e in stance)


def test_baseline_is_yanked_by_the_hole_without_its_gate():
    """Control for the test above: the authors' median rule without a gate follows it."""
    cfg = StanceFootBaselineConfig(max_correction_m=math.inf)
    a = np.array([e.offset_m for e in run(StanceFootBaseline(cfg), seed=3).estimates])
    holed = run(StanceFootBaseline(cfg), seed=3, hole_step=20)
    b = np.array([e.offset_m for e in holed.estimates])
    assert np.abs(a - b).max() > 0.04


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_without_drift_offset_stays_within_the_noise(seed):
    noise = 0.005
    r = run(DriftEstimator(DriftEstimatorConfig(contact_sigma_m=noise)), seed=seed,
            drift_per_touchdown_m=0.0, contact_noise_m=noise, step_length_m=0.0,
            premapped=True)
    off = np.array([e.offset_m for e in r.estimates])
    sig = np.array([e.sigma_m for e in r.estimates])
    assert np.sqrt(np.mean(off**2)) < noise
    assert np.abs(off).max() < 3 * noise
    assert np.all(sig < 2 * noise)  # it does not believe in drift either


def test_without_drift_walking_map_error_within_the_noise():
    noise = 0.005
    r = run(DriftEstimator(DriftEstimatorConfig(contact_sigma_m=noise)), seed=5,
            drift_per_touchdown_m=0.0, contact_noise_m=noise)
    assert r.map_rms_m(SKIP) < noise


@pytest.mark.parametrize("make", [DriftEstimator, StanceFootBaseline])
def test_shift_map_and_shift_cloud_are_equivalent(make):
    """The sign convention: shifting the stored map by (offset - applied) with
    FootPatch.map_shift_m = applied gives the same estimates as shifting the clouds."""
    kw = {"seed": 8, "contact_noise_m": 0.005, "n_steps": 30}
    a = run(make(), apply_mode="shift_cloud", **kw)
    b = run(make(), apply_mode="shift_map", **kw)
    np.testing.assert_allclose([e.offset_m for e in a.estimates],
                               [e.offset_m for e in b.estimates], atol=1e-9)
    np.testing.assert_allclose(a.map_error_rms_m, b.map_error_rms_m, atol=1e-9, equal_nan=True)


def test_same_seed_same_result():
    a = run(DriftEstimator(), seed=9, contact_noise_m=0.01, drift_touchdown_sigma_m=0.003)
    b = run(DriftEstimator(), seed=9, contact_noise_m=0.01, drift_touchdown_sigma_m=0.003)
    assert [e.offset_m for e in a.estimates] == [e.offset_m for e in b.estimates]


def test_impact_bias_measurably_helps():
    """Against the zero-mean random walk (no bias state) on the 1 cm per step walk."""
    with_bias = run(DriftEstimator(), seed=0)
    without = run(DriftEstimator(DriftEstimatorConfig(estimate_impact_bias=False)), seed=0)
    assert 2 * with_bias.map_rms_m(SKIP) < without.map_rms_m(SKIP)


def test_bench_drift_reports_every_method_and_case(tmp_path):
    """The benchmark runs end to end (short) and writes the project's JSON shape."""
    import argparse
    import json

    from footholds_benchmarks import bench_drift

    report = bench_drift.run(argparse.Namespace(seeds=1, steps=20))
    path = tmp_path / "drift.json"
    report.write(path)
    data = json.loads(path.read_text())
    assert data["benchmark"] == "drift"
    methods = {r["method"] for r in data["results"]}
    assert {"footholds", "authors", "authors_ungated", "uncorrected"} <= methods
    noisy = [r for r in data["results"]
             if r["case"] == {"sequence": "walk", "drift_mm_per_step": 10, "contact_noise_mm": 20}
             and r["metric"] == "map_rms_error"]
    err = {r["method"]: r["value"] for r in noisy}
    assert err["footholds"] < err["authors"] and err["footholds"] < err["uncorrected"]
    timing = [r for r in data["results"] if r["metric"] == "update_time"]
    assert timing and all(r["n"] > 0 and r["median"] > 0 for r in timing)
