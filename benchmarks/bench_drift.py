"""``footholds bench drift``: stance-foot drift correction, accuracy and time per update.

Every method runs in closed loop (``mapping_service.drift.run_drift_loop``):
a simulated forward camera fuses cells 0.75-2.0 m ahead of the pelvis into a
map at 30 Hz, corrupted by the odom drift at observation time, and before each
cloud update the corrector sees the stance foot (odom) and the map cells under
it. Methods, on the same seeded sequences:

* ``footholds``: :class:`mapping_service.drift.DriftEstimator` (gtsam smoother);
* ``authors``: the paper's rule (7.5 cm median, shift only under 2.5 cm);
* ``authors_ungated``: the same without the 2.5 cm gate;
* ``footholds_nobias``: the smoother without the per-touchdown drift state;
* ``uncorrected``.

Cases: the synthetic walk of :class:`~mapping_service.drift.DriftScenario`
(1 cm upward drift per touchdown, 60 steps, 0 or 2 cm contact noise), stepping
in place on a premapped patch, the same walk over +-8 cm platforms, and, when
``sim.trajectory`` is importable, its ``ScriptedWalk`` up the paper's 15 cm
stairs with its own drift injection (5 mm per touchdown plus a random walk,
vertical only). Figures: offset RMS error against the true accumulated drift,
RMS map error (corrected map in odom vs the true terrain in odom, 0.5 m
behind to 2 m ahead of the pelvis), both in mm, over touchdowns 5 onwards,
pooled over the seeds; wall time per ``update`` call (all calls, and the
calls that added a measurement: for the smoother those run gtsam).

Timing is wall time on a shared machine: noisy.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from foothold_api.messages import StanceSide
from mapping_service.drift import (
    DriftConfig,
    DriftCorrector,
    DriftEstimate,
    DriftEstimator,
    DriftEstimatorConfig,
    DriftScenario,
    DriftSimResult,
    FootPatch,
    StanceFootBaseline,
    StanceFootBaselineConfig,
    TerrainGrid,
    WalkEvent,
    make_drift_corrector,
    run_drift_loop,
    simulate_drift,
)

from .common import BenchReport, versions

NAME = "drift"
HELP = "stance-foot drift correction: gtsam smoother vs the authors' rule (error, ms/update)"

__all__ = ["NAME", "HELP", "add_arguments", "run", "TimedCorrector", "scripted_walk_case"]

SKIP = 5  # touchdowns before the feet reach observed cells


class TimedCorrector:
    """Wraps a corrector and records the wall time of each ``update`` (ms)."""

    def __init__(self, inner: DriftCorrector) -> None:
        self.inner = inner
        self.ms: list[float] = []
        self.accepted: list[bool] = []

    def reset(self) -> None:
        self.inner.reset()

    @property
    def estimate(self) -> DriftEstimate:
        return self.inner.estimate

    def update(self, t_s: float, stance_side: StanceSide,
               stance_foot_position_odom: npt.ArrayLike, touchdown: bool,
               patch: FootPatch | None) -> DriftEstimate:
        t0 = time.perf_counter()
        r = self.inner.update(t_s, stance_side, stance_foot_position_odom, touchdown, patch)
        self.ms.append((time.perf_counter() - t0) * 1e3)
        self.accepted.append(r.accepted)
        return r


def _methods(contact_sigma_m: float) -> dict[str, Callable[[], DriftCorrector]]:
    smoother = DriftEstimatorConfig(contact_sigma_m=contact_sigma_m)
    return {
        "footholds": lambda: DriftEstimator(smoother),
        "authors": lambda: StanceFootBaseline(),
        "authors_ungated": lambda: StanceFootBaseline(
            StanceFootBaselineConfig(max_correction_m=math.inf)),
        "footholds_nobias": lambda: DriftEstimator(
            DriftEstimatorConfig(contact_sigma_m=contact_sigma_m, estimate_impact_bias=False)),
        "uncorrected": lambda: make_drift_corrector(DriftConfig(method="none")),
    }


def scripted_walk_case(seed: int, *, n_steps: int = 40, cloud_rate_hz: float = 30.0,
                       ) -> tuple[TerrainGrid, list[WalkEvent]] | None:
    """Terrain grid and cloud-rate events from ``sim.trajectory.ScriptedWalk`` on stairs.

    Up and down four 15 cm steps (the paper's rise) with 1 m treads; the walk
    is cut to the steps that fit on the course (about 56). Returns None when
    ``sim.trajectory`` is not importable. Only the vertical
    drift is kept (the walk's xy random walk is set to 0): the simulated map
    is indexed at true xy.
    """
    try:
        from sim.terrain import make_terrain
        from sim.trajectory import ScriptedWalk, WalkConfig
    except ImportError:
        return None
    terrain = make_terrain("stairs", direction="up_down", tread_m=1.0, rise_m=0.15)
    cfg = WalkConfig(drift_sigma_xy_m_per_sqrt_s=0.0)
    walk = ScriptedWalk(terrain, cfg, rng=np.random.default_rng(seed))
    # The course ends at the terrain's +x bound: stop while the camera still sees it.
    x_max = float(terrain.bounds_xy[1][0])
    step_m = cfg.speed_mps * cfg.step_period_s
    n_steps = min(n_steps, int(math.floor((x_max - 2.0 - 0.5) / step_m)))
    duration = n_steps * cfg.step_period_s
    res = 0.025
    xs = np.arange(-1.0, x_max - 1e-6, res)
    ys = np.arange(-0.5, 0.5 + 1e-9, res)
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    grid = TerrainGrid(float(xs[0]), float(ys[0]), res, terrain.height(xy))
    events: list[WalkEvent] = []
    last_cloud = -1
    last_step = -1
    for s in walk.samples(duration):
        cloud = int(math.floor(s.t_s * cloud_rate_hz + 1e-9))
        if cloud == last_cloud:
            continue
        last_cloud = cloud
        est = s.estimated_state
        foot = np.array(est.stance_foot_pose[:3, 3], dtype=np.float64)
        events.append(WalkEvent(
            t_s=s.t_s, stance_side=est.stance, foot_position_odom=foot,
            touchdown=s.step_index != last_step, drift_z_m=float(s.drift_m[2]),
            pelvis_x_m=float(s.true_state.base_pose[0, 3]),
        ))
        last_step = s.step_index
    return grid, events


@dataclass
class _Pool:
    offset_err: list[float]
    map_err: list[float]
    ms_all: list[float]
    ms_meas: list[float]
    accepted: int = 0
    touchdowns: int = 0


def _pool_add(pool: _Pool, r: DriftSimResult, timed: TimedCorrector) -> None:
    e = r.est_offset_m[SKIP:] - r.true_offset_m[SKIP:]
    pool.offset_err.extend(e.tolist())
    m = r.map_error_rms_m[SKIP:]
    pool.map_err.extend(m[np.isfinite(m)].tolist())
    pool.ms_all.extend(timed.ms)
    pool.ms_meas.extend(t for t, a in zip(timed.ms, timed.accepted, strict=True) if a)
    pool.accepted += int(r.accepted[SKIP:].sum())
    pool.touchdowns += int(r.accepted[SKIP:].size)


def _cases(args: argparse.Namespace) -> Iterator[tuple[dict[str, Any], float, Callable[..., Any]]]:
    """(case, contact sigma for the smoother, runner(corrector, seed) -> DriftSimResult)."""
    n = args.steps

    def synth(**kw: Any) -> Callable[[DriftCorrector, int], DriftSimResult]:
        sc = DriftScenario(n_steps=n, **kw)
        return lambda c, seed: simulate_drift(c, sc, rng=np.random.default_rng(seed))

    yield {"sequence": "walk", "drift_mm_per_step": 10, "contact_noise_mm": 0}, 0.01, synth()
    yield ({"sequence": "walk", "drift_mm_per_step": 10, "contact_noise_mm": 20}, 0.02,
           synth(contact_noise_m=0.02))
    yield ({"sequence": "in_place", "drift_mm_per_step": 10, "contact_noise_mm": 20}, 0.02,
           synth(contact_noise_m=0.02, step_length_m=0.0, premapped=True))
    yield ({"sequence": "platforms", "drift_mm_per_step": 10, "contact_noise_mm": 5}, 0.01,
           synth(contact_noise_m=0.005, terrain="steps"))
    if scripted_walk_case(0, n_steps=2) is not None:
        def walk(c: DriftCorrector, seed: int) -> DriftSimResult:
            case = scripted_walk_case(seed, n_steps=n)
            assert case is not None
            grid, events = case
            return run_drift_loop(c, grid, events, rng=np.random.default_rng(seed + 1000))

        yield ({"sequence": "sim_trajectory_stairs", "drift_mm_per_step": 5,
                "contact_noise_mm": 0}, 0.01, walk)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, default=5, help="sequences per case (default 5)")
    parser.add_argument("--steps", type=int, default=60, help="touchdowns per sequence")


def run(args: argparse.Namespace) -> BenchReport:
    report = BenchReport(NAME, params={
        "seeds": args.seeds, "steps": args.steps, "skip_touchdowns": SKIP,
        "cloud_rate_hz": 30.0, "crop_m": [0.75, 2.0], "patch_side_m": 0.075,
        "smoother": "DriftEstimatorConfig defaults, contact_sigma_m set to the case's noise "
                    "(0.01 m when noise-free)",
        "versions": versions("gtsam", "numpy"),
    })
    for case, contact_sigma, runner in _cases(args):
        pools: dict[str, _Pool] = {}
        for name, make in _methods(contact_sigma).items():
            pool = _Pool([], [], [], [])
            for seed in range(args.seeds):
                timed = TimedCorrector(make())
                _pool_add(pool, runner(timed, seed), timed)
            pools[name] = pool
            off = np.asarray(pool.offset_err)
            report.add_value(case, name, "offset_rms_error", "mm",
                             1e3 * float(np.sqrt(np.mean(off**2))))
            mp = np.asarray(pool.map_err)
            report.add_value(case, name, "map_rms_error", "mm",
                             1e3 * float(np.sqrt(np.mean(mp**2))) if mp.size else math.nan)
            report.add_value(case, name, "accepted_stances", "1",
                             pool.accepted / max(pool.touchdowns, 1))
            if name in ("footholds", "authors"):
                report.add_stats(case, name, "update_time", "ms", pool.ms_all)
                if pool.ms_meas:
                    report.add_stats(case, name, "update_time_with_measurement", "ms",
                                     pool.ms_meas)
        f, a = pools["footholds"], pools["authors"]

        def rms(x: list[float]) -> float:
            return float(np.sqrt(np.mean(np.square(x))))

        report.add_ratio(case, "authors/footholds offset_rms_error",
                         rms(a.offset_err) / rms(f.offset_err))
        report.add_ratio(case, "authors/footholds map_rms_error",
                         rms(a.map_err) / rms(f.map_err))
        report.add_ratio(case, "authors_ungated/footholds map_rms_error",
                         rms(pools["authors_ungated"].map_err) / rms(f.map_err))
        report.add_ratio(case, "authors/footholds median update_time",
                         float(np.median(a.ms_all)) / float(np.median(f.ms_all)))
    return report
