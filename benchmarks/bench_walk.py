"""``footholds bench walk``: closed-loop walking success, real-time factor and solve times.

Cases (issue 9): flat ground at 0.75 m/s; stairs up and down, 15 cm x 1 m at
0.75 m/s and 15 cm x 0.5 m at 0.5 m/s; a 9 cm curb up and down at 0.5 m/s;
random stepping stones (sides 0.5-0.7 m drawn per trial, gaps 0.2 m) at
0.5 m/s. Trial ``k`` of every case uses seed ``k`` (initial joint
perturbation, stone sizes), so a trial's outcome depends on its case and seed
only. A trial succeeds when the pelvis passes 1 m beyond the last height
change of the course without a fall and every touchdown lies on a true
steppable face: the toe and heel points of the foot where it came to rest
(both in contact), within 2 cm of a face (``cli_walk.touchdown_on_face``); the
JSON also counts the touchdowns whose foot frame was off a face at first
contact (the rule of rounds 1-4: a foot landing pitched has its frame several
cm above the face it rests on). Ground-truth footholds in-process (the
service's wire adds nothing to these figures; ``footholds walk --footholds
service`` runs it).

Trials run in ``--jobs`` worker processes (spawned, one PyBullet client
each). Everything but the timings is identical to a serial run (``--jobs
1``): each trial is a fresh simulation seeded by its seed, and the results are
put back in (case, seed) order. The real-time factor of a trial is its
simulated time over the wall time of its control loop (``simulate_walk``'s
``real_time_factor``); with several jobs the trials share the machine's cores
with each other (and with whatever else runs), so the JSON records the number
of jobs, the CPU count and the load average at each trial's start, and a
CPU-time real-time factor (simulated time over the trial process's CPU time,
world and controller setup included), which other processes disturb less.

Besides the standard rows and ratios the JSON has a ``"trials"`` list: one
record per trial (case, seed, success, fall time, touchdowns off faces with
their positions, real-time factors, OSC tick and MPFC solve statistics);
``--records PATH`` also appends each record to a JSON-lines file as its trial
ends. Trials are submitted seed by seed across the cases, so an interrupted
run holds about as many trials of every case.

The anchor is the paper's reported behaviour (success on these stairs in
simulation) and ANCHOR_FACTS' measured closed-loop real-time factor (about
1.6x with a 2 ms MPFC at 50 Hz and a camera); ratios against the latter are
reported.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import logging
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .common import BenchReport, stats

NAME = "walk"
HELP = "walking success over seeded trials, real-time factor, OSC and MPFC times"

#: ANCHOR_FACTS, "Measured here": PyBullet + pinocchio closed loop, 1 kHz physics and OSC.
ANCHOR_RTF = 1.6

CASES: dict[str, dict[str, Any]] = {
    "flat_0.75": {"terrain": "flat", "speed": 0.75},
    "stairs_15cm_1m_0.75": {"terrain": "stairs", "speed": 0.75},
    "stairs_15cm_0.5m_0.5": {"terrain": "stairs_short", "speed": 0.5},
    "curb_9cm_0.5": {"terrain": "curb", "speed": 0.5},
    "stepping_stones_0.5": {"terrain": "stepping_stones", "speed": 0.5},
}

log = logging.getLogger(__name__)


def default_jobs() -> int:
    """Worker processes by default: ``min(2, cpu count)``."""
    return max(1, min(2, os.cpu_count() or 1))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``footholds bench walk``."""
    parser.add_argument("--trials", type=int, default=20, help="seeded trials per case")
    parser.add_argument("--cases", default=",".join(CASES),
                        help=f"comma-separated subset of {', '.join(CASES)}")
    parser.add_argument("--max-time", type=float, default=30.0,
                        help="simulated seconds per trial before it counts as a failure")
    parser.add_argument("--jobs", type=int, default=default_jobs(),
                        help="trials run in this many worker processes at once "
                             "(default min(2, cpus); 1: in this process)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--max-wall", type=float, default=0.0,
                        help="start no trial after this many wall-clock seconds (0: no limit); "
                             "the report then covers the finished trials")
    parser.add_argument("--walker", metavar="KEY=VALUE", action="append", default=[],
                        help="a WalkerConfig field for every trial (repeatable; numbers are "
                             "floats, else strings), e.g. alip_residual_horizon_gain=0.5")
    parser.add_argument("--records", metavar="PATH",
                        help="also append each trial's record to this JSON-lines file as the "
                             "trial finishes (kept if the run is interrupted)")


@dataclass
class TrialResult:
    """One trial: its JSON record and the raw tick times (pooled into the case rows)."""

    record: dict[str, Any]
    osc_ms: list[float] = field(default_factory=list)
    mpfc_ms: list[float] = field(default_factory=list)


def _tick_stats(samples: list[float]) -> dict[str, float | int] | None:
    return stats(samples) if samples else None


def parse_walker_overrides(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings to a WalkerConfig mapping (validated by building the config).

    Values are parsed as :func:`sim.cli_sim.parse_assignments` parses them.

    Raises
    ------
    foothold_api.errors.ConfigError
        On an item without ``=``, an unknown field or a value the config rejects.
    """
    from controller_client.walker import WalkerConfig
    from foothold_api.config import from_mapping
    from sim.cli_sim import parse_assignments

    out = parse_assignments(items)
    from_mapping(WalkerConfig, out)
    return out


def run_trial(case_name: str, seed: int, max_time_s: float,
              walker: dict[str, Any] | None = None) -> TrialResult:
    """Run trial ``seed`` of case ``case_name`` (a fresh simulation; any process).

    Parameters
    ----------
    case_name : str
        Key of :data:`CASES`.
    seed : int
        Seeds the initial joint perturbation and, on stepping stones, the stone sizes.
    max_time_s : float
        Simulated time limit, s.
    walker : dict, optional
        WalkerConfig fields replacing the defaults (:func:`parse_walker_overrides`).

    Returns
    -------
    TrialResult
        ``record`` is JSON-ready; an exception inside the trial is recorded in
        ``record["error"]`` and counts as a failure.
    """
    from controller_client.cli_walk import (
        WalkSetup,
        course_end_x,
        simulate_walk,
        terrain_params,
        touchdown_on_face,
    )
    from controller_client.walker import WalkerConfig
    from foothold_api.config import from_mapping
    from sim.terrain import make_terrain

    case = CASES[case_name]
    overrides: dict[str, Any] = {}
    if case["terrain"] == "stepping_stones":
        rng = np.random.default_rng(seed)
        overrides = {"stone_length_m": float(rng.uniform(0.5, 0.7)),
                     "stone_width_m": float(rng.uniform(0.5, 0.7)), "seed": seed}
    record: dict[str, Any] = {"case": case_name, "seed": seed, "speed_mps": case["speed"],
                              "terrain_overrides": overrides,
                              "loadavg_1min_start": os.getloadavg()[0]}
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        name, params = terrain_params(case["terrain"])
        params.update(overrides)
        goal = course_end_x(make_terrain(name, **params)) + 1.0
        res = simulate_walk(WalkSetup(terrain=case["terrain"], speed_mps=case["speed"],
                                      duration_s=max_time_s, seed=seed, goal_x_m=goal,
                                      terrain_overrides=overrides,
                                      walker=from_mapping(WalkerConfig, walker or {})))
    except Exception as exc:  # noqa: BLE001 - one broken trial must not end the benchmark
        log.warning("%s seed %d raised %s: %s", case_name, seed, type(exc).__name__, exc)
        record.update(success=False, error=f"{type(exc).__name__}: {exc}")
        return TrialResult(record)
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    s = res.summary
    off = [[round(float(v), 4) for v in td.position] for td in res.log.touchdowns
           if not touchdown_on_face(res.terrain, td)]
    record.update(
        success=bool(s["reached_goal"] and s["touchdowns_off_footholds"] == 0),
        reached_goal=bool(s["reached_goal"]), goal_x_m=goal, fell=bool(s["fell"]),
        fall_time_s=s["fall_time_s"] if s["fell"] else None, sim_time_s=s["sim_time_s"],
        distance_m=s["distance_m"],
        mean_velocity_mps=s["mean_velocity_mps"], touchdowns=s["touchdowns"],
        touchdowns_off_footholds=s["touchdowns_off_footholds"], touchdowns_off_xyz_m=off,
        touchdowns_off_footholds_first_contact=s["touchdowns_off_footholds_first_contact"],
        touchdowns_never_flat=s["touchdowns_never_flat"],
        mpfc_failures=s["mpfc_failures"], osc_failures=s["osc_failures"],
        real_time_factor=s["real_time_factor"],
        real_time_factor_cpu=s["sim_time_s"] / cpu_s if cpu_s > 0 else math.nan,
        trial_wall_s=wall_s, trial_cpu_s=cpu_s,
        osc_tick_ms=_tick_stats(res.log.osc_times_ms),
        mpfc_solve_ms=_tick_stats(res.log.mpfc_times_ms))
    # NaN (e.g. a mean velocity of a walk too short to have one) is not JSON: null instead.
    for k, v in record.items():
        if isinstance(v, float) and not math.isfinite(v):
            record[k] = None
    return TrialResult(record, list(res.log.osc_times_ms), list(res.log.mpfc_times_ms))


def _worker_init(log_level: int) -> None:
    logging.basicConfig(level=log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def run_trials(tasks: list[tuple[str, int]], max_time_s: float, jobs: int,
               progress: bool = False, records_path: str | None = None,
               max_wall_s: float = 0.0,
               walker: dict[str, Any] | None = None) -> list[TrialResult]:
    """Run ``(case, seed)`` trials, ``jobs`` at a time; results in ``tasks`` order.

    ``jobs == 1`` runs them in this process; otherwise in spawned worker
    processes (no state shared with this one). The outcome of every trial
    does not depend on ``jobs`` (only its timings do). With ``records_path``
    each record is appended to that JSON-lines file as soon as its trial ends.
    With ``max_wall_s > 0`` no trial starts once that much wall time has passed
    (trials already running finish); the result then holds the finished ones.
    ``walker`` replaces WalkerConfig defaults in every trial.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc="bench walk", unit="trial", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)
    out: list[TrialResult | None] = [None] * len(tasks)
    ok = 0

    def done(i: int, r: TrialResult) -> None:
        nonlocal ok
        out[i] = r
        if records_path is not None:
            with open(records_path, "a") as f:
                f.write(json.dumps(r.record) + "\n")
        ok += bool(r.record["success"])
        bar.set_postfix_str(f"{ok} ok, last {r.record['case']} seed {r.record['seed']}")
        bar.update(1)

    deadline = time.perf_counter() + max_wall_s if max_wall_s > 0 else math.inf
    try:
        if jobs == 1:
            for i, (name, seed) in enumerate(tasks):
                if time.perf_counter() >= deadline:
                    break
                done(i, run_trial(name, seed, max_time_s, walker))
        else:
            ctx = multiprocessing.get_context("spawn")
            with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx,
                                        initializer=_worker_init,
                                        initargs=(logging.getLogger().getEffectiveLevel(),)
                                        ) as pool:
                futures = {pool.submit(run_trial, name, seed, max_time_s, walker): i
                           for i, (name, seed) in enumerate(tasks)}
                for fut in cf.as_completed(futures):
                    if fut.cancelled():
                        continue
                    done(futures[fut], fut.result())
                    if time.perf_counter() >= deadline:
                        for other in futures:
                            other.cancel()  # only those not yet started
    finally:
        bar.close()
    return [r for r in out if r is not None]


class WalkReport(BenchReport):
    """The standard report plus a ``"trials"`` list of per-trial records."""

    def __init__(self, benchmark: str, params: dict[str, Any]) -> None:
        super().__init__(benchmark, params)
        self.trials: list[dict[str, Any]] = []

    def to_json(self) -> dict[str, Any]:
        out = super().to_json()
        out["trials"] = self.trials
        return out


def _osc_solver_comparison(report: BenchReport, n: int = 300) -> None:
    """OSC tick (pinocchio + QP) with DAQP (the project's choice) and OSQP, same states."""
    from controller_client.osc import BipedOsc, OscConfig, OscReference
    from controller_client.robot import RobotSample
    from controller_client.swing import SwingConfig, SwingTrajectory
    from sim.biped import biped_model, generate_urdf

    from .common import time_calls

    model = biped_model()
    urdf = generate_urdf(model)
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(20):
        q = model.nominal_vector() + rng.normal(scale=0.02, size=len(model.joint_names))
        samples.append(RobotSample(
            time_s=0.0, base_position=np.array([0.0, 0.0, model.nominal_base_height_m]),
            base_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
            base_linear_velocity=rng.normal(scale=0.1, size=3),
            base_angular_velocity=rng.normal(scale=0.1, size=3),
            joint_names=model.joint_names, joint_positions=q,
            joint_velocities=rng.normal(scale=0.2, size=len(model.joint_names))))
    for solver in ("daqp", "osqp"):
        osc = BipedOsc(urdf, model.joint_names, model.torque_limits_nm, OscConfig(solver=solver))
        osc.wbm.set_from_sample(samples[0])
        foot = osc.wbm.frame_pose(osc.f_foot["left"])[:3, 3]
        start = osc.wbm.frame_pose(osc.f_foot["right"])[:3, 3]
        traj = SwingTrajectory.plan(start, start + [0.25, 0.0, 0.0], 0.32, SwingConfig())
        ref = OscReference("left", False, foot, 0.85, swing=traj, swing_time_s=0.1)
        counter = iter(range(10**9))

        def tick(osc: BipedOsc = osc, ref: OscReference = ref,
                 counter: Any = counter) -> None:
            osc.compute(samples[next(counter) % len(samples)], ref)

        report.add_stats({"case": "osc_single_stance"}, "footholds" if solver == "daqp"
                         else "osqp", "osc_tick", "ms", time_calls(tick, n))


def _case_rows(report: BenchReport, name: str, rows: list[TrialResult]) -> None:
    case = CASES[name]
    key = {"case": name, "speed_mps": case["speed"]}
    recs = [r.record for r in rows]
    n_ok = sum(bool(r["success"]) for r in recs)
    report.add_value(key, "footholds", "trials", "count", len(recs))
    report.add_value(key, "footholds", "successes", "count", n_ok)
    report.add_value(key, "footholds", "success_rate", "1", n_ok / len(recs))
    report.add_value(key, "footholds", "falls", "count", sum(bool(r.get("fell")) for r in recs))
    report.add_value(key, "footholds", "trials_with_touchdowns_off_faces", "count",
                     sum(r.get("touchdowns_off_footholds", 0) > 0 for r in recs))
    report.add_value(key, "footholds", "touchdowns_off_footholds", "count",
                     sum(r.get("touchdowns_off_footholds", 0) for r in recs))
    report.add_value(key, "footholds", "touchdowns_off_footholds_first_contact", "count",
                     sum(r.get("touchdowns_off_footholds_first_contact", 0) for r in recs))
    report.add_value(key, "footholds", "reached_goal", "count",
                     sum(bool(r.get("reached_goal")) for r in recs))
    report.add_value(key, "footholds", "errors", "count", sum("error" in r for r in recs))
    fall_t = [r["fall_time_s"] for r in recs if r.get("fell") and r.get("fall_time_s")]
    if fall_t:
        report.add_stats(key, "footholds", "fall_time", "s", fall_t)
    rtf = [r["real_time_factor"] for r in recs if r.get("real_time_factor") is not None]
    if rtf:
        report.add_stats(key, "footholds", "real_time_factor", "x", rtf)
        report.add_stats(key, "footholds", "real_time_factor_cpu", "x",
                         [r["real_time_factor_cpu"] for r in recs
                          if r.get("real_time_factor_cpu") is not None])
        report.add_ratio(key, "footholds median real_time_factor / anchor 1.6x",
                         float(np.median(rtf)) / ANCHOR_RTF)
    osc = [t for r in rows for t in r.osc_ms]
    if osc:
        report.add_stats(key, "footholds", "osc_tick", "ms", osc)
    mp = [t for r in rows for t in r.mpfc_ms]
    if mp:
        report.add_stats(key, "footholds", "mpfc_solve", "ms", mp)
    log.info("%s: %d/%d succeeded", name, n_ok, len(recs))


def run(args: argparse.Namespace) -> BenchReport:
    """Run the trials of every selected case."""
    names = [c for c in args.cases.split(",") if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        raise ValueError(f"unknown cases {unknown}; valid: {list(CASES)}")
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    jobs = int(getattr(args, "jobs", default_jobs()))
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    walker = parse_walker_overrides(list(getattr(args, "walker", None) or []))
    # Seed-major order: an interrupted run has about as many trials of every case.
    tasks = [(name, seed) for seed in range(args.trials) for name in names]
    import controller_client

    report = WalkReport(NAME, params={
        "trials": args.trials, "max_time_s": args.max_time, "cases": names,
        "physics_hz": 1000, "osc_hz": 1000, "mpfc_hz": 100, "seeds": f"0..{args.trials - 1}",
        "walker_overrides": walker, "jobs": jobs, "concurrent_trials": min(jobs, len(tasks)),
        "cpu_count": os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
        "controller_code": os.path.dirname(os.path.abspath(controller_client.__file__)),
        "real_time_factor": "per trial: simulated time / wall time of its control loop, "
                            "with concurrent_trials trials running at once",
        "real_time_factor_cpu": "per trial: simulated time / CPU time of the trial "
                                "(setup included)"})
    # The solver comparison first, before the workers load the machine.
    _osc_solver_comparison(report)
    rows_osc = {r["method"]: r for r in report.results if r["metric"] == "osc_tick"}
    report.add_ratio({"case": "osc_single_stance"}, "osqp/footholds(daqp) median osc_tick",
                     rows_osc["osqp"]["median"] / rows_osc["footholds"]["median"])
    t0 = time.perf_counter()
    results = run_trials(tasks, args.max_time, jobs,
                         progress=not getattr(args, "no_progress", False),
                         records_path=getattr(args, "records", None),
                         max_wall_s=float(getattr(args, "max_wall", 0.0)), walker=walker)
    report.params["wall_s"] = time.perf_counter() - t0
    report.params["trials_finished"] = len(results)
    report.params["stopped_by_max_wall"] = len(results) < len(tasks)
    report.params["loadavg_end"] = list(os.getloadavg())
    results.sort(key=lambda r: (names.index(r.record["case"]), r.record["seed"]))
    report.trials = [r.record for r in results]
    for name in names:
        rows = [r for r in results if r.record["case"] == name]
        if rows:
            _case_rows(report, name, rows)
    return report
