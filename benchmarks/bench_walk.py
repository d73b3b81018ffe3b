"""``footholds bench walk``: closed-loop walking success, real-time factor and solve times.

Cases (issue 9): flat ground at 0.75 m/s; stairs up and down, 15 cm x 1 m at
0.75 m/s and 15 cm x 0.5 m at 0.5 m/s; a 9 cm curb up and down at 0.5 m/s;
random stepping stones (sides 0.5-0.7 m drawn per trial, gaps 0.2 m) at
0.5 m/s. Each trial is seeded (initial joint perturbation, stone sizes). A
trial succeeds when the pelvis passes 1 m beyond the last height change of
the course without a fall and every touchdown lies on a true steppable face
(2 cm tolerance). Ground-truth footholds in-process (the service's wire adds
nothing to these figures; ``footholds walk --footholds service`` runs it).

The anchor is the paper's reported behaviour (success on these stairs in
simulation) and ANCHOR_FACTS' measured closed-loop real-time factor (about
1.6x with a 2 ms MPFC at 50 Hz and a camera); ratios against the latter are
reported.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

import numpy as np

from .common import BenchReport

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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``footholds bench walk``."""
    parser.add_argument("--trials", type=int, default=20, help="seeded trials per case")
    parser.add_argument("--cases", default=",".join(CASES),
                        help=f"comma-separated subset of {', '.join(CASES)}")
    parser.add_argument("--max-time", type=float, default=30.0,
                        help="simulated seconds per trial before it counts as a failure")


def _trial(case: dict[str, Any], seed: int, max_time_s: float) -> dict[str, Any]:
    from controller_client.cli_walk import WalkSetup, course_end_x, simulate_walk, terrain_params
    from sim.terrain import make_terrain

    overrides: dict[str, Any] = {}
    if case["terrain"] == "stepping_stones":
        rng = np.random.default_rng(seed)
        overrides = {"stone_length_m": float(rng.uniform(0.5, 0.7)),
                     "stone_width_m": float(rng.uniform(0.5, 0.7)), "seed": seed}
    name, params = terrain_params(case["terrain"])
    params.update(overrides)
    goal = course_end_x(make_terrain(name, **params)) + 1.0
    res = simulate_walk(WalkSetup(terrain=case["terrain"], speed_mps=case["speed"],
                                  duration_s=max_time_s, seed=seed, goal_x_m=goal,
                                  terrain_overrides=overrides))
    s = res.summary
    s["success"] = bool(s["reached_goal"] and s["touchdowns_off_footholds"] == 0)
    s["osc_ms"] = res.log.osc_times_ms
    s["mpfc_ms"] = res.log.mpfc_times_ms
    return s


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


def run(args: argparse.Namespace) -> BenchReport:
    """Run the trials of every selected case."""
    names = [c for c in args.cases.split(",") if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        raise ValueError(f"unknown cases {unknown}; valid: {list(CASES)}")
    report = BenchReport(NAME, params={"trials": args.trials, "max_time_s": args.max_time,
                                       "cases": names, "physics_hz": 1000, "osc_hz": 1000,
                                       "mpfc_hz": 100})
    _osc_solver_comparison(report)
    rows_osc = {r["method"]: r for r in report.results if r["metric"] == "osc_tick"}
    report.add_ratio({"case": "osc_single_stance"}, "osqp/footholds(daqp) median osc_tick",
                     rows_osc["osqp"]["median"] / rows_osc["footholds"]["median"])
    for name in names:
        case = CASES[name]
        rows = [_trial(case, seed, args.max_time) for seed in range(args.trials)]
        key = {"case": name, "speed_mps": case["speed"]}
        n_ok = sum(r["success"] for r in rows)
        report.add_value(key, "footholds", "success_rate", "1", n_ok / len(rows))
        report.add_value(key, "footholds", "falls", "count", sum(bool(r["fell"]) for r in rows))
        report.add_value(key, "footholds", "touchdowns_off_footholds", "count",
                         sum(r["touchdowns_off_footholds"] for r in rows))
        report.add_stats(key, "footholds", "real_time_factor", "x",
                         [r["real_time_factor"] for r in rows])
        report.add_stats(key, "footholds", "osc_tick", "ms",
                         [t for r in rows for t in r["osc_ms"]])
        mp = [t for r in rows for t in r["mpfc_ms"]]
        if mp:
            report.add_stats(key, "footholds", "mpfc_solve", "ms", mp)
        rtf = float(np.median([r["real_time_factor"] for r in rows]))
        report.add_ratio(key, "footholds median real_time_factor / anchor 1.6x", rtf / ANCHOR_RTF)
        log.info("%s: %d/%d succeeded", name, n_ok, len(rows))
    return report
