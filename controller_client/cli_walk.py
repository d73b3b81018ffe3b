"""``footholds walk``: the biped walking in PyBullet with the MPFC and the OSC.

::

    footholds walk --terrain stairs --speed 0.75 [--gui] [--record FILE] [--plot PNG]

Builds the terrain and its PyBullet world, the project's biped, and the
walker; footholds come from the mapping service's ground-truth mode over
``foothold_api`` (``--footholds service``, the default: the service runs on a
thread with loopback sockets, in simulated time), or straight from the
terrain in-process (``--footholds truth``, what tests and the benchmark use).
Prints a summary: distance, falls, touchdowns outside true footholds, MPFC
and OSC timing, real-time factor.

This module is an application entry point: it imports ``sim`` (PyBullet)
lazily, inside the functions that build the simulation, so the controller
library itself never depends on the simulator.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller_client.osc import OscConfig
from controller_client.swing import SwingConfig
from controller_client.walker import (
    TerrainFootholds,
    Touchdown,
    WalkerConfig,
    WalkLog,
    make_walker,
    run_walk,
    walker_mpfc_params,
)

__all__ = ["WalkSetup", "WalkResult", "simulate_walk", "summarize", "register",
           "touchdown_on_face", "TOUCHDOWN_TOL_M",
           "BLADE_FOOT_WIDTH_M", "TERRAIN_CHOICES", "course_end_x", "terrain_params"]

logger = logging.getLogger(__name__)

#: Sole width used for walking. The default biped's 4 cm box sole tips onto
#: an edge in single stance (it has no ankle roll), shifting the contact line
#: by 2 cm and widening the lateral gait step after step; 1 cm is close to
#: Cassie's blade foot, which the ALIP's point contact models.
BLADE_FOOT_WIDTH_M = 0.01

TERRAIN_CHOICES = ("flat", "stairs", "stairs_short", "curb", "stepping_stones")

#: Tolerance (m) of the touchdown check, horizontal and vertical (the benchmark's rule).
TOUCHDOWN_TOL_M = 0.02


def touchdown_on_face(terrain: Any, td: Touchdown, tol_m: float = TOUCHDOWN_TOL_M,
                      at: str = "settled") -> bool:
    """Whether a touchdown lies on a true steppable face of ``terrain``.

    ``at="settled"`` (the benchmark's rule): where the foot came to rest, its toe
    point, its heel point and the foot frame between them (the whole blade,
    ``Touchdown.settled_toe`` / ``settled_heel``) each within ``tol_m`` of a
    steppable face, so a foot resting across a nosing (heel on the upper tread,
    toe on the lower, its middle in the air: seen pitched 47 deg on the 1 m
    stairs) is off; a touchdown whose foot never rested with toe and heel in
    contact falls back to its first-contact foot frame. ``at="first"``:
    the foot frame at the first toe or heel contact (a foot landing pitched has it
    several cm above the face it then rests on: the rule of rounds 1-4).
    """
    if at not in ("settled", "first"):
        raise ValueError(f"touchdown_on_face: at must be 'settled' or 'first', got {at!r}")
    if at == "settled" and td.settled_toe is not None and td.settled_heel is not None:
        pts = np.stack([td.settled_toe, td.settled_heel,
                        0.5 * (td.settled_toe + td.settled_heel)])
        return bool(np.all(terrain.is_on_steppable_face(pts, tol_m=tol_m)))
    return bool(terrain.is_on_steppable_face(td.position, tol_m=tol_m))



def course_end_x(terrain: Any, default_m: float = 6.0) -> float:
    """x (m) of the last height change along y = 0 (the end of the course), or ``default_m``."""
    lo, hi = terrain.bounds_xy
    xs = np.arange(0.0, float(hi[0]), 0.01)
    h = np.asarray(terrain.height(np.column_stack([xs, np.zeros_like(xs)])), dtype=float)
    h = np.where(np.isnan(h), -10.0, h)
    change = np.nonzero(np.abs(np.diff(h)) > 0.01)[0]
    return float(xs[change[-1] + 1]) if len(change) else default_m


def terrain_params(name: str) -> tuple[str, dict[str, Any]]:
    """``make_terrain`` name and parameters of a walk terrain choice (the issue's cases)."""
    if name == "flat":
        return "flat", {}
    if name == "stairs":  # 15 cm x 1 m, up then down
        return "stairs", {"rise_m": 0.15, "tread_m": 1.0, "n_steps": 3, "direction": "up_down"}
    if name == "stairs_short":  # 15 cm x 0.5 m
        return "stairs", {"rise_m": 0.15, "tread_m": 0.5, "n_steps": 3, "direction": "up_down"}
    if name == "curb":
        return "curb", {"rise_m": 0.09, "direction": "up_down"}
    if name == "stepping_stones":
        return "stepping_stones", {"stone_length_m": 0.6, "stone_width_m": 0.6,
                                   "gap_x_m": 0.2, "gap_y_m": 0.2}
    raise ValueError(f"unknown terrain {name!r}; valid: {', '.join(TERRAIN_CHOICES)}")


@dataclass
class WalkSetup:
    """One simulated walk.

    ``push`` is ``(time_s, impulse_ns (3,))`` applied to the pelvis.
    ``seed`` draws the initial perturbation (joint angles +-``init_noise_rad``).
    ``goal_x_m`` ends the walk when the pelvis passes that x.
    ``source_factory(terrain)`` overrides the foothold source (tests).
    ``swing``, ``osc`` replace the default swing and OSC settings;
    ``mpfc_overrides`` are ``MPFCParams`` fields replacing the defaults
    (experiments: the walker's own defaults are used otherwise).
    """

    terrain: str = "flat"
    speed_mps: float = 0.5
    duration_s: float = 10.0
    seed: int = 0
    init_noise_rad: float = 0.01
    push: tuple[float, np.ndarray] | None = None
    gui: bool = False
    footholds: str = "truth"
    terrain_overrides: dict[str, Any] = field(default_factory=dict)
    walker: WalkerConfig = field(default_factory=WalkerConfig)
    goal_x_m: float | None = None
    source_factory: Callable[[Any], Any] | None = None
    swing: SwingConfig | None = None
    osc: OscConfig | None = None
    mpfc_overrides: dict[str, Any] = field(default_factory=dict)


@dataclass
class WalkResult:
    """A walk's log with its summary figures."""

    log: WalkLog
    summary: dict[str, Any]
    terrain: Any


def summarize(log: WalkLog, terrain: Any, wall_s: float, speed_mps: float) -> dict[str, Any]:
    """Distance, falls, touchdowns off true footholds, timing and real-time factor."""
    path = log.path()
    sim_s = log.times_s[-1] if log.times_s else 0.0
    on = [touchdown_on_face(terrain, td) for td in log.touchdowns]
    on_first = [touchdown_on_face(terrain, td, at="first") for td in log.touchdowns]
    v = np.array(log.com_velocity) if log.com_velocity else np.zeros((1, 3))
    n = len(v)
    walk_v = v[int(0.4 * n):, 0] if n > 10 else v[:, 0]

    def pct(a: list[float], q: float) -> float:
        return float(np.percentile(a, q)) if a else math.nan

    return {
        "sim_time_s": sim_s,
        "distance_m": float(path[-1, 0] - path[0, 0]) if len(path) else 0.0,
        "fell": log.fell,
        "fall_time_s": log.fall_time_s,
        "touchdowns": len(log.touchdowns),
        "touchdowns_off_footholds": int(len(on) - sum(on)),
        "touchdowns_off_footholds_first_contact": int(len(on_first) - sum(on_first)),
        "touchdowns_never_flat": sum(td.settled_toe is None for td in log.touchdowns),
        "mean_velocity_mps": float(walk_v.mean()) if len(walk_v) else math.nan,
        "velocity_error_mps": float(abs(walk_v.mean() - speed_mps)) if len(walk_v) else math.nan,
        "mpfc_ms_median": pct(log.mpfc_times_ms, 50), "mpfc_ms_p99": pct(log.mpfc_times_ms, 99),
        "osc_ms_median": pct(log.osc_times_ms, 50), "osc_ms_p99": pct(log.osc_times_ms, 99),
        "mpfc_failures": log.mpfc_failures, "osc_failures": log.osc_failures,
        "real_time_factor": sim_s / wall_s if wall_s > 0 else math.nan,
        "foothold_policy": dict(log.policy_counts),
    }


def simulate_walk(setup: WalkSetup, clock: Callable[[], float] = time.perf_counter
                  ) -> WalkResult:
    """Run one walk in PyBullet (see :class:`WalkSetup`)."""
    from sim.biped import BipedSpec, biped_model, generate_urdf
    from sim.pybullet_robot import PyBulletRobot
    from sim.terrain import make_terrain
    from sim.world import World, WorldConfig

    name, params = terrain_params(setup.terrain)
    params.update(setup.terrain_overrides)
    terrain = make_terrain(name, **params)
    world = World(terrain, WorldConfig(mode="gui" if setup.gui else "direct"))
    model = biped_model(BipedSpec(foot_width_m=BLADE_FOOT_WIDTH_M))
    robot = PyBulletRobot(world, model)
    rng = np.random.default_rng(setup.seed)
    robot.reset_standing()
    q = model.nominal_vector() + rng.uniform(-setup.init_noise_rad, setup.init_noise_rad,
                                              len(model.joint_names))
    robot.biped.reset(robot.biped.base_pose(), q)
    source: Any
    closers: list[Callable[[], None]] = []
    if setup.source_factory is not None:
        source = setup.source_factory(terrain)
    elif setup.footholds == "truth":
        source = TerrainFootholds(terrain)
    else:
        source, closers = _service_source(
            terrain, lambda: round(robot.step_count * robot.time_step_s * 1e9))
    mpfc_params = walker_mpfc_params(setup.walker, model.total_mass_kg,
                                     **setup.mpfc_overrides)
    walker = make_walker(
        robot, generate_urdf(model), source, mass_kg=model.total_mass_kg,
        speed_command=lambda t: (setup.speed_mps, 0.0), config=setup.walker, clock=clock,
        osc_config=setup.osc, mpfc_params=mpfc_params, swing_config=setup.swing)
    events = []
    if setup.push is not None:
        t_push, imp = setup.push
        events.append((t_push, lambda r: r.apply_base_impulse(np.asarray(imp, dtype=float))))
    t0 = clock()
    try:
        goal = setup.goal_x_m
        log = run_walk(robot, walker, setup.duration_s, events,
                       stop_when=None if goal is None else (lambda s: s.base_position[0] >= goal))
    finally:
        for c in closers:
            c()
        robot.close()
    wall = clock() - t0
    summary = summarize(log, terrain, wall, setup.speed_mps)
    path = log.path()
    summary["reached_goal"] = bool(goal is not None and len(path) and not log.fell
                                   and path[-1, 0] >= goal - 0.01)
    return WalkResult(log, summary, terrain)


def _service_source(terrain: Any, clock_ns: Callable[[], int]
                    ) -> tuple[Any, list[Callable[[], None]]]:
    """Footholds from the mapping service's ground-truth mode over foothold_api.

    The service runs on a thread of this process with its own sockets on
    loopback (random ports); the walker sends it ``RobotState`` stamped in
    simulated time and subscribes to its ``FootholdSet``s. The service's
    clock is the simulation's (``clock_ns``), so ``source_age_s`` is measured
    in the same time base as the stamps.
    """
    import threading

    from controller_client.walker import ServiceFootholds
    from foothold_api.transport import ChannelEndpoints, FootholdSubscriber, StateSender
    from mapping_service.service import MappingService
    from mapping_service.truth_source import TruthSource

    svc = MappingService(TruthSource(terrain), ChannelEndpoints.from_base("tcp://127.0.0.1:0"),
                         clock_ns=clock_ns)
    stop = threading.Event()
    thread = threading.Thread(target=svc.run, kwargs={"should_stop": stop.is_set},
                              name="mapping-service", daemon=True)
    thread.start()
    sub = FootholdSubscriber(svc.endpoints.footholds, latest_only=True)
    sender = StateSender(svc.endpoints.state)

    def close() -> None:
        logger.info("mapping service counters: %s; subscriber: %s", svc.counters, sub.stats)
        stop.set()
        thread.join(timeout=5.0)
        sub.close()
        sender.close()
        svc.close()

    return ServiceFootholds(sub.receive_latest, sender.send), [close]


def plot_walk(result: WalkResult, path: str) -> None:
    """Save a top view of the path, the touchdowns and the true footholds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    for f in result.terrain.faces():
        v = f.vertices_xy
        ax.fill(v[:, 0], v[:, 1], alpha=0.25, color="tab:green")
    p = result.log.path()
    ax.plot(p[:, 0], p[:, 1], "k-", lw=1, label="pelvis")
    for td in result.log.touchdowns:
        ok = touchdown_on_face(result.terrain, td)
        ax.plot(td.position[0], td.position[1], "o" if ok else "x",
                color="tab:blue" if td.side == "left" else "tab:red", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"walk: {result.summary['distance_m']:.2f} m, fell={result.summary['fell']}")
    lo = p.min(axis=0) - 0.5 if len(p) else np.array([-1, -1])
    hi = p.max(axis=0) + 0.5 if len(p) else np.array([1, 1])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(min(lo[1], -1.0), max(hi[1], 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _run(args: argparse.Namespace) -> int:
    setup = WalkSetup(terrain=args.terrain, speed_mps=args.speed, duration_s=args.duration,
                      seed=args.seed, gui=args.gui, footholds=args.footholds)
    res = simulate_walk(setup)
    s = res.summary
    print(f"terrain {args.terrain}, speed {args.speed} m/s, {s['sim_time_s']:.2f} s simulated")
    print(f"distance          {s['distance_m']:.2f} m (mean velocity {s['mean_velocity_mps']:.3f}"
          f" m/s)")
    print(f"falls             {int(s['fell'])}" + (f" (at {s['fall_time_s']:.2f} s)"
                                                   if s["fell"] else ""))
    print(f"touchdowns        {s['touchdowns']}, outside true footholds: "
          f"{s['touchdowns_off_footholds']} (resting foot; at first contact "
          f"{s['touchdowns_off_footholds_first_contact']})")
    print(f"MPFC solve        median {s['mpfc_ms_median']:.2f} ms, p99 {s['mpfc_ms_p99']:.2f} ms"
          f" ({s['mpfc_failures']} failed)")
    print(f"OSC tick          median {s['osc_ms_median']:.2f} ms, p99 {s['osc_ms_p99']:.2f} ms"
          f" ({s['osc_failures']} failed)")
    print(f"real-time factor  {s['real_time_factor']:.2f}x")
    if args.record:
        rec = {"summary": s, "times_s": res.log.times_s[::10],
               "base_xyz": [p.tolist() for p in res.log.base_xyz[::10]],
               "touchdowns": [{"time_s": t.time_s, "side": t.side,
                               "position": t.position.tolist(), "target": t.target.tolist(),
                               "settled_toe": None if t.settled_toe is None
                               else t.settled_toe.tolist(),
                               "settled_heel": None if t.settled_heel is None
                               else t.settled_heel.tolist()}
                              for t in res.log.touchdowns]}
        with open(args.record, "w") as fh:
            json.dump(rec, fh, indent=1, default=float)
        print(f"recorded          {args.record}")
    if args.plot:
        plot_walk(res, args.plot)
        print(f"plot              {args.plot}")
    return 1 if s["fell"] else 0


def register(subparsers: Any) -> None:
    """Add ``footholds walk``."""
    p = subparsers.add_parser("walk", help="walk the biped in PyBullet with the MPFC and OSC",
                              description=__doc__.splitlines()[0])
    p.add_argument("--terrain", choices=TERRAIN_CHOICES, default="flat")
    p.add_argument("--speed", type=float, default=0.5, help="commanded speed, m/s")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gui", action="store_true", help="PyBullet GUI (needs a display)")
    p.add_argument("--footholds", choices=("truth", "service"), default="service",
                   help="terrain footholds in-process, or the mapping service over foothold_api")
    p.add_argument("--record", metavar="FILE", help="write the summary and trajectory as JSON")
    p.add_argument("--plot", metavar="PNG", help="save a plot of path, footsteps, footholds")
    p.set_defaults(func=_run)
