"""``footholds bench sim``: simulated depth camera frame rate and biped physics step rate.

Cases:

- camera at 160x90, 320x180 and 848x480 (D455-like, default noise on,
  seeded): time per ``DepthCamera.capture`` (render + noise + packaging into
  a ``PointCloudFrame``) and per ``render_depth`` alone, on the stairs
  terrain with the biped standing in view; frames per second from the
  median capture time.
- physics: the biped standing under joint PD control at 1 kHz; time per
  step (PD law + torque command + ``stepSimulation``), in blocks of 100
  steps, and steps per second from the median.

Anchor: ARCHITECTURE.md's measured TinyRenderer cost, 0.34 us per pixel;
the ratio ``measured/expected`` (render time over 0.34 us x pixels) is
reported per resolution. Results on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator

import numpy as np

from .common import BenchReport, time_calls

NAME = "sim"
HELP = "depth-camera frames/s at 160x90, 320x180, 848x480; biped physics steps/s"

#: TinyRenderer cost measured on this project's machines (ARCHITECTURE.md).
ANCHOR_US_PER_PIXEL = 0.34
RESOLUTIONS = ((160, 90), (320, 180), (848, 480))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=30,
                        help="frames per resolution (a third of them at 848x480)")
    parser.add_argument("--steps", type=int, default=3000, help="physics steps (multiple of 100)")
    parser.add_argument("--terrain", default="stairs", help="built-in terrain name")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> BenchReport:
    import pybullet as pb

    from sim.camera import CameraConfig, DepthCamera
    from sim.terrain import make_terrain
    from sim.world import World

    report = BenchReport(NAME, params={
        "frames": args.frames, "steps": args.steps, "terrain": args.terrain, "seed": args.seed,
        "anchor_us_per_pixel": ANCHOR_US_PER_PIXEL, "physics_time_step_s": 0.001,
        "pybullet_api_version": pb.getAPIVersion(),
    })
    terrain = make_terrain(args.terrain)
    with World(terrain) as world:
        robot = world.add_biped()
        T_base = robot.stand_at((0.0, 0.0), clearance_m=0.002)
        T_cam = T_base @ robot.model.T_base_camera
        for w, h in RESOLUTIONS:
            n = args.frames if w < 800 else max(3, args.frames // 3)
            cam = DepthCamera(CameraConfig(width_px=w, height_px=h),
                              rng=np.random.default_rng(args.seed))
            case = {"resolution": f"{w}x{h}", "pixels": w * h}
            stamp = iter(range(10**9))

            def capture(cam: DepthCamera = cam, stamp: Iterator[int] = stamp) -> object:
                return cam.capture(world, T_cam, stamp_ns=next(stamp))

            def render(cam: DepthCamera = cam) -> object:
                return cam.render_depth(world, T_cam)

            cap = time_calls(capture, n, warmup=2)
            ren = time_calls(render, n, warmup=1)
            report.add_stats(case, "footholds", "capture_time", "ms", cap)
            row = report.add_stats(case, "footholds", "render_time", "ms", ren)
            report.add_value(case, "footholds", "frames_per_s", "1/s", 1e3 / float(np.median(cap)))
            expected_ms = ANCHOR_US_PER_PIXEL * w * h * 1e-3
            report.add_value(case, "tinyrenderer_anchor", "render_time", "ms", expected_ms)
            report.add_ratio(case, "measured/expected median render_time",
                             row["median"] / expected_ms)

        qn = robot.model.nominal_vector()
        kp = np.array([400.0, 400.0, 600.0, 600.0, 200.0] * 2)
        kd = np.array([10.0, 10.0, 15.0, 15.0, 5.0] * 2)
        blocks = max(1, args.steps // 100)
        per_step_ms = []
        for _ in range(blocks):
            t0 = time.perf_counter()
            for _ in range(100):
                robot.set_torques(robot.pd_torques(qn, kp, kd))
                world.step()
            per_step_ms.append((time.perf_counter() - t0) * 1e3 / 100)
        fell = abs(robot.base_pose()[2, 3] - T_base[2, 3]) > 0.05
        case = {"physics": "biped_standing_pd", "time_step_s": world.time_step_s}
        report.add_stats(case, "footholds", "step_time", "ms", per_step_ms)
        med = float(np.median(per_step_ms))
        report.add_value(case, "footholds", "steps_per_s", "1/s", 1e3 / med)
        report.add_value(case, "footholds", "real_time_factor", "1",
                         world.time_step_s * 1e3 / med)
        report.add_value(case, "footholds", "fell", "bool", float(fell))
    return report
