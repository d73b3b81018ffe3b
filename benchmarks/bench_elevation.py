"""``footholds bench elevation``: elevation-map update time against a per-point NumPy anchor.

For each point count (20 k ... 1 M) and grid (160x160 at 2.5 cm and 400x400 at
1 cm, both 4 m, the paper's map size) it times :meth:`ElevationMap.update` on
synthetic depth frames (a 16:9 pinhole camera 1 m above a floor with a few
boxes, structured-light noise, 1 % outliers) on the CPU with ``--threads``
torch threads (2 by default; the map's default configuration fuses frames
under ``ElevationMapConfig.cpu_parallel_min_points`` on one of them) and on
CUDA when present. The timed update is the whole :meth:`ElevationMap.update`,
preprocessing (crop) included. The anchor is a
straightforward NumPy implementation of the same update written here
(``np.add.at`` scatter per point, ``np.lexsort`` for the re-seed median), run
in the same process on the same frames; the final maps of the two are
compared (``max_abs_height_diff_vs_numpy``).

It also runs a soak: ``--soak-updates`` updates (10,000; 1,000 with
``--quick``) of a robot walking at 0.5 m/s (so the grid recentres), and
reports the update time of the first and the last tenth and the process's
resident memory before and after, so a slowdown or a leak over minutes of
running shows up.

Timings on a shared machine are noisy: each case also reports the process
CPU time per update, which other processes disturb less than wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing
import os
import resource
import time
from typing import Any

import numpy as np
import torch

from foothold_api.messages import Header, PointCloudFrame, RobotState
from mapping_service.elevation import ElevationMap, ElevationMapConfig
from mapping_service.preprocess import PreprocessConfig

from .common import BenchReport

NAME = "elevation"
HELP = "elevation-map update time (CPU/CUDA) vs a per-point NumPy anchor; soak test"

__all__ = ["NAME", "HELP", "add_arguments", "run", "synthetic_frames", "NumpyElevationMap"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", default="20000,50000,100000,300000,1000000",
                        help="comma-separated point counts")
    parser.add_argument("--grids", default="160,400", help="cells per side (4 m map)")
    parser.add_argument("--repeats", type=int, default=40, help="timed updates per case")
    parser.add_argument("--anchor-repeats", type=int, default=5,
                        help="timed NumPy anchor updates per case")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--devices", default="auto",
                        help="comma-separated devices, or auto (cpu, and cuda if present)")
    parser.add_argument("--soak-updates", type=int, default=None,
                        help="updates of the soak test (default 10000, 1000 with --quick)")
    parser.add_argument("--soak-points", type=int, default=20000)
    parser.add_argument("--quick", action="store_true",
                        help="fewer repeats and a 1,000-update soak")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--omp-wait-policy", choices=("passive", "active", "inherit"),
                        default="passive",
                        help="OpenMP wait policy of the measuring process (passive: idle torch "
                             "threads sleep instead of spinning; the measurement then runs in a "
                             "fresh process, since the policy is read when OpenMP loads)")


# --------------------------------------------------------------------------------------
# Synthetic frames
# --------------------------------------------------------------------------------------


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def synthetic_frames(n_points: int, n_frames: int, rng: np.random.Generator,
                     x0: float = 0.0) -> list[PointCloudFrame]:
    """Frames of ``~n_points`` (rows x cols) of a camera 1 m up, pitched 0.75 rad down.

    The scene is a floor at z = 0 with three 0.1-0.2 m boxes; the hit points
    are found analytically (floor plane, box tops), then noise from the
    structured-light model (D435 coefficients) and 1 % outliers 0.3 m off
    are added in the sensor frame.
    """
    rows = max(1, int(round(math.sqrt(n_points * 9 / 16))))
    cols = max(1, n_points // rows)
    zs = math.tan(math.radians(29.0)) * np.linspace(1.0, -1.0, rows)
    ys = math.tan(math.radians(43.5)) * np.linspace(1.0, -1.0, cols)
    d_s = np.stack(np.broadcast_arrays(1.0, ys[None, :], zs[:, None]), -1).reshape(-1, 3)
    pose = np.eye(4)
    pose[:3, :3] = _rot_y(0.75)
    pose[:3, 3] = (x0, 0.0, 1.0)
    d_o = d_s @ pose[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(d_o[:, 2] < 0, -1.0 / d_o[:, 2], np.nan)  # floor
        for cx, cy, half, top in ((x0 + 1.0, 0.3, 0.15, 0.2), (x0 + 1.4, -0.4, 0.2, 0.1),
                                  (x0 + 1.7, 0.1, 0.1, 0.15)):
            lt = (top - 1.0) / d_o[:, 2]
            px = x0 + d_o[:, 0] * lt
            py = d_o[:, 1] * lt
            on = (lt > 0) & (np.abs(px - cx) < half) & (np.abs(py - cy) < half) & (lt < lam)
            lam = np.where(on, lt, lam)
    base = d_s * lam[:, None]
    a, b, c, k = 0.000611, 0.003587, 0.3515, 0.01576
    frames = []
    for _ in range(n_frames):
        depth = base[:, 0]
        sig = np.column_stack([a + b * (depth - c) ** 2, k * depth, k * depth])
        pts = base + rng.standard_normal(base.shape) * sig
        out = rng.random(len(pts)) < 0.01
        pts[out, 0] += 0.3
        frames.append(PointCloudFrame(Header(), pts.astype(np.float32), pose,
                                      image_shape=(rows, cols)))
    return frames


def _robot(x: float) -> RobotState:
    base = np.eye(4)
    base[0, 3] = x
    far = np.eye(4)
    far[0, 3] = x - 10.0
    return RobotState(Header(), base, np.zeros(6), far, far)


# --------------------------------------------------------------------------------------
# The anchor: a straightforward NumPy implementation of the same update
# --------------------------------------------------------------------------------------


class NumpyElevationMap:
    """The update of :class:`ElevationMap` (feet far away, no voxel filter) in plain NumPy.

    Written directly from the algorithm in ``mapping_service/elevation.py``'s
    docstring: per-point ``np.add.at`` scatters, ``np.lexsort`` for the
    re-seed median, the same visibility ray subset. float64 throughout.
    """

    def __init__(self, cfg: ElevationMapConfig) -> None:
        self.cfg = cfg
        n = cfg.cells_per_side
        self.n = n
        self.h = np.zeros((n, n))
        self.p = np.full((n, n), np.inf)
        self.count = np.zeros((n, n), np.int64)
        self.rej = np.zeros((n, n))
        self.rej_frames = np.zeros((n, n), np.int64)
        self.origin = (-(n // 2), -(n // 2))
        self.t_last: float | None = None
        self.updates = 0

    def _shift(self, a: np.ndarray, dx: int, dy: int, fill: Any) -> np.ndarray:
        out = np.full_like(a, fill)
        n = self.n
        if abs(dx) < n and abs(dy) < n:
            out[max(-dx, 0):n - max(dx, 0), max(-dy, 0):n - max(dy, 0)] = \
                a[max(dx, 0):n - max(-dx, 0), max(dy, 0):n - max(-dy, 0)]
        return out

    def update(self, frame: PointCloudFrame, state: RobotState, t: float) -> None:
        cfg, pc, nm = self.cfg, self.cfg.preprocess, self.cfg.noise
        res, n = cfg.resolution_m, self.n
        if self.t_last is not None:
            self.p += cfg.process_noise_m2_per_s * (t - self.t_last)
        new = (math.floor(state.base_pose[0, 3] / res) - n // 2,
               math.floor(state.base_pose[1, 3] / res) - n // 2)
        dx, dy = new[0] - self.origin[0], new[1] - self.origin[1]
        if dx or dy:
            self.h = self._shift(self.h, dx, dy, 0.0)
            self.p = self._shift(self.p, dx, dy, np.inf)
            self.count = self._shift(self.count, dx, dy, 0)
            self.rej = self._shift(self.rej, dx, dy, 0.0)
            self.rej_frames = self._shift(self.rej_frames, dx, dy, 0)
            self.origin = new
        self.t_last = t
        self.updates += 1
        pts = frame.points.astype(np.float64)
        rot, tr = frame.sensor_pose[:3, :3], frame.sensor_pose[:3, 3]
        d = pts[:, 0]
        keep = (d >= pc.min_depth_m) & (d <= pc.max_depth_m)
        if frame.image_shape is not None:
            rows, cols = frame.image_shape
            nb = int(math.ceil(pc.near_band_fraction * rows - 1e-9))
            if nb:
                keep[(rows - nb) * cols:] = False
        q = pts @ rot.T
        gx = (q[:, 0] + tr[0] - self.origin[0] * res) / res
        gy = (q[:, 1] + tr[1] - self.origin[1] * res) / res
        zr = q[:, 2]
        with np.errstate(invalid="ignore"):
            keep &= (zr <= cfg.max_height_above_sensor_m) & (gx >= 0) & (gx < n) & (gy >= 0) \
                & (gy < n)
        ix = np.where(keep, gx, 0).astype(np.int64)
        iy = np.where(keep, gy, 0).astype(np.int64)
        if cfg.visibility_clearing:
            self._visibility(gx, gy, zr, keep, ix, iy, tr)
        self._drop()
        idx = np.flatnonzero(keep)
        ix, iy, z, dd = ix[idx], iy[idx], zr[idx] + tr[2], d[idx]
        alpha = rot[2, 0] ** 2
        sn = nm.scale * (nm.normal_a_m + nm.normal_b_per_m * (dd - nm.normal_c_m) ** 2)
        r = sn**2 * alpha + (nm.scale * nm.lateral_factor * dd) ** 2 * (1 - alpha)
        w = 1.0 / r
        hc, pcell = self.h[ix, iy], self.p[ix, iy]
        e = z - hc
        with np.errstate(invalid="ignore"):
            acc = e * e <= cfg.mahalanobis_gate**2 * (pcell + r)
        n_all = np.zeros((n, n))
        n_acc = np.zeros((n, n))
        w_acc = np.zeros((n, n))
        we_acc = np.zeros((n, n))
        np.add.at(n_all, (ix, iy), 1.0)
        np.add.at(n_acc, (ix[acc], iy[acc]), 1.0)
        np.add.at(w_acc, (ix[acc], iy[acc]), w[acc])
        np.add.at(we_acc, (ix[acc], iy[acc]), w[acc] * e[acc])
        valid = np.isfinite(self.p)
        n_rej = n_all - n_acc
        seen = n_all > 0
        dis = n_rej > n_acc
        # An empty cell accumulates the points it receives until seed_min_points.
        self.rej = np.where(seen, np.where(dis | ~valid, self.rej + np.where(valid, n_rej, n_all),
                                           0.0), self.rej)
        self.rej_frames = np.where(seen, np.where(dis, self.rej_frames + 1, 0), self.rej_frames)
        changed = (self.rej_frames >= cfg.reseed_frames) & (self.rej >= cfg.reseed_min_points)
        cand = seen & ((~valid & (self.rej >= cfg.seed_min_points)) | changed)
        # Re-seed candidates: median of the frame's points per cell, gate around it. A valid
        # cell adopts the re-seed only when the gated points are at least
        # reseed_min_agreement of the frame's points in it; otherwise it fuses as usual.
        adopt = np.zeros((n, n), bool)
        sel = cand[ix, iy]
        if sel.any():
            rx, ry, rz, rr, rw = ix[sel], iy[sel], z[sel], r[sel], w[sel]
            lin = rx * n + ry
            order = np.lexsort((rz, lin))
            lin, rz, rr, rw = lin[order], rz[order], rr[order], rw[order]
            cells, start, cnt = np.unique(lin, return_index=True, return_counts=True)
            med = rz[start + (cnt - 1) // 2]
            seg = np.repeat(np.arange(len(cells)), cnt)
            dv = rz - med[seg]
            a = dv * dv <= 2.0 * cfg.mahalanobis_gate**2 * rr
            ws = np.zeros(len(cells))
            wd = np.zeros(len(cells))
            ns = np.zeros(len(cells))
            np.add.at(ws, seg[a], rw[a])
            np.add.at(wd, seg[a], rw[a] * dv[a])
            np.add.at(ns, seg[a], 1.0)
            ci, cj = cells // n, cells % n
            ok = ~valid[ci, cj] | (ns >= cfg.reseed_min_agreement * cnt)
            adopt[ci[ok], cj[ok]] = True
            seed = (ci[ok], cj[ok], (med + wd / ws)[ok],
                    np.maximum(1.0 / ws, cfg.min_variance_m2)[ok], ns[ok].astype(np.int64))
        fuse = valid & (n_acc > 0) & ~adopt
        with np.errstate(divide="ignore", invalid="ignore"):
            info = 1.0 / self.p + w_acc
            self.h = np.where(fuse, self.h + we_acc / info, self.h)
            self.p = np.where(fuse, np.maximum(1.0 / info, cfg.min_variance_m2), self.p)
        self.count = np.where(fuse, self.count + n_acc.astype(np.int64), self.count)
        if adopt.any():
            ci, cj, hs, ps, cs = seed
            self.h[ci, cj] = hs
            self.p[ci, cj] = ps
            self.count[ci, cj] = cs
            self.rej[ci, cj] = 0.0
            self.rej_frames[ci, cj] = 0

    def _drop(self) -> None:
        bad = np.isfinite(self.p) & (self.p > self.cfg.max_variance_m2)
        self.p[bad] = np.inf
        self.h[bad] = 0.0
        self.count[bad] = 0
        self.rej[bad] = 0.0
        self.rej_frames[bad] = 0

    def _visibility(self, gx, gy, zr, keep, ix, iy, tr) -> None:
        cfg, n, res = self.cfg, self.n, self.cfg.resolution_m
        npts = len(gx)
        stride = max(1, -(-npts // cfg.visibility_rays))
        cand = np.arange((self.updates - 1) % stride, npts, stride)
        cand = cand[keep[cand]]
        he, pe = self.h[ix[cand], iy[cand]], self.p[ix[cand], iy[cand]]
        floor = he - (tr[2] + cfg.visibility_margin_m) - cfg.mahalanobis_gate * np.sqrt(pe)
        cand = cand[zr[cand] >= floor]
        if len(cand) == 0:
            return
        sgx = (tr[0] - self.origin[0] * res) / res
        sgy = (tr[1] - self.origin[1] * res) / res
        dx, dy, dz = gx[cand] - sgx, gy[cand] - sgy, zr[cand]
        length = np.hypot(dx, dy)
        valid = np.isfinite(self.p)
        top = self.h[valid].max() if valid.any() else -np.inf
        level = top - tr[2] - cfg.visibility_margin_m
        with np.errstate(invalid="ignore", divide="ignore"):
            t0 = np.clip(np.where(dz < 0, level / np.minimum(dz, -1e-9), 0.0), 0.0, 1.0)
        span = 1.0 - t0
        k = int(math.ceil((span * length).max())) + 1
        t = t0[:, None] + span[:, None] * ((np.arange(k) + 0.5) / k)[None, :]
        px = sgx + dx[:, None] * t
        py = sgy + dy[:, None] * t
        ztop = dz[:, None] * t + (math.sqrt(2.0) * np.abs(dz) / np.maximum(length, 1e-6))[:, None]
        inside = (px >= 0) & (px < n) & (py >= 0) & (py < n) & ((1 - t) * length[:, None] >= 1)
        ci = np.where(inside, px, 0).astype(np.int64)
        cj = np.where(inside, py, 0).astype(np.int64)
        limit = np.where(np.isfinite(self.p[ci, cj]),
                         self.h[ci, cj] - (tr[2] + cfg.visibility_margin_m), -np.inf)
        hit = np.zeros((n, n), bool)
        conflict = inside & (ztop < limit)
        hit[ci[conflict], cj[conflict]] = True
        self.p[hit] += cfg.visibility_variance_m2


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _time_map(m: Any, frames: list[PointCloudFrame], n: int, device: str,
              t0: float) -> tuple[list[float], list[float], float]:
    wall, cpu = [], []
    t = t0
    for k in range(n):
        fr = frames[k % len(frames)]
        state = _robot(0.0)  # building the message (~0.2 ms of checks) is not the update
        _sync(device)
        w0, c0 = time.perf_counter(), time.process_time()
        m.update(fr, state, t)
        _sync(device)
        wall.append((time.perf_counter() - w0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        t += 1.0 / 30.0
    return wall, cpu, t


def _cfg(cells: int) -> ElevationMapConfig:
    return ElevationMapConfig(length_m=4.0, resolution_m=4.0 / cells,
                              preprocess=PreprocessConfig())


_ARG_NAMES = ("points", "grids", "repeats", "anchor_repeats", "threads", "devices",
              "soak_updates", "soak_points", "quick", "seed", "omp_wait_policy")


def run(args: argparse.Namespace) -> BenchReport:
    """Run the benchmark, in a fresh process when the OpenMP wait policy must change.

    With the default (active) policy, an idle torch thread spins; on a machine
    whose cores are shared with other processes two spinning threads slow
    every update down by 10-50x (measured here: 100 k points, 2 threads, 187
    ms median active vs 4.7 ms passive).
    """
    opts = {k: getattr(args, k) for k in _ARG_NAMES}
    want = args.omp_wait_policy
    if want == "inherit" or os.environ.get("OMP_WAIT_POLICY", "").lower() == want:
        return _run_here(opts)
    ctx = multiprocessing.get_context("spawn")
    old = os.environ.get("OMP_WAIT_POLICY")
    os.environ["OMP_WAIT_POLICY"] = want.upper()
    try:
        with ctx.Pool(1) as pool:
            return pool.apply(_run_here, (opts,))
    finally:
        if old is None:
            del os.environ["OMP_WAIT_POLICY"]
        else:
            os.environ["OMP_WAIT_POLICY"] = old


def _run_here(opts: dict[str, Any]) -> BenchReport:
    args = argparse.Namespace(**opts)
    torch.set_num_threads(args.threads)
    points = [int(p) for p in args.points.split(",") if p]
    grids = [int(g) for g in args.grids.split(",") if g]
    repeats = max(5, args.repeats // 4) if args.quick else args.repeats
    anchor_repeats = max(2, args.anchor_repeats // 2) if args.quick else args.anchor_repeats
    soak_n = args.soak_updates or (1000 if args.quick else 10000)
    devices = (["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
               if args.devices == "auto" else args.devices.split(","))
    rng = np.random.default_rng(args.seed)
    report = BenchReport(NAME, params={
        "points": points, "grids": grids, "repeats": repeats, "anchor_repeats": anchor_repeats,
        "threads": args.threads, "devices": devices, "soak_updates": soak_n,
        "soak_points": args.soak_points, "quick": bool(args.quick), "map_length_m": 4.0,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"),
        "map_cpu_parallel_min_points": ElevationMapConfig().cpu_parallel_min_points,
        "note": "wall-clock on a shared machine; update_cpu_time is process CPU time; frames "
                "under map_cpu_parallel_min_points are fused on one torch thread (the map's "
                "default), larger ones on --threads",
    })
    for cells in grids:
        cfg = _cfg(cells)
        for npts in points:
            frames = synthetic_frames(npts, 4, rng)
            case = {"points": frames[0].points.shape[0], "grid": f"{cells}x{cells}"}
            medians = {}
            for dev in devices:
                m = ElevationMap(cfg, device=dev)
                _time_map(m, frames, 3, dev, 0.0)  # warm-up: seeds the map
                wall, cpu, _ = _time_map(m, frames, repeats, dev, 1.0)
                method = "footholds" if dev == "cpu" else f"footholds-{dev}"
                row = report.add_stats({**case, "device": dev}, method, "update_time", "ms", wall)
                report.add_stats({**case, "device": dev}, method, "update_cpu_time", "ms", cpu)
                medians[dev] = row["median"]
                if dev.startswith("cuda"):
                    report.add_value({**case, "device": dev}, method, "peak_gpu_memory", "MB",
                                     torch.cuda.max_memory_allocated() / 2**20)
            anchor = NumpyElevationMap(cfg)
            _time_map(anchor, frames, 3, "cpu", 0.0)
            a_wall, _, _ = _time_map(anchor, frames, anchor_repeats, "cpu", 1.0)
            arow = report.add_stats({**case, "device": "cpu"}, "numpy", "update_time", "ms",
                                    a_wall)
            for dev, med in medians.items():
                report.add_ratio({**case, "device": dev}, "numpy/footholds median update_time",
                                 arow["median"] / med)
            # Same frames, same order, from empty: the two implementations must agree.
            m = ElevationMap(dataclasses.replace(cfg, dtype="float64"))
            ref = NumpyElevationMap(cfg)
            for k in range(4):
                m.update(frames[k], _robot(0.0), k / 30.0)
                ref.update(frames[k], _robot(0.0), k / 30.0)
            s = m.snapshot()
            ref_valid = np.isfinite(ref.p)
            both = s.valid & ref_valid
            diff = float(np.max(np.abs(s.height_m[both] - ref.h[both]))) if both.any() else 0.0
            report.add_value(case, "footholds", "max_abs_height_diff_vs_numpy", "m", diff)
            report.add_value(case, "footholds", "valid_cells_differing_vs_numpy", "1",
                             float(np.sum(s.valid != ref_valid)))
    report.add_value({}, "footholds", "peak_rss", "MB",
                     resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    _soak(report, soak_n, args.soak_points, rng, devices)
    return report


def _soak(report: BenchReport, n_updates: int, n_points: int, rng: np.random.Generator,
          devices: list[str]) -> None:
    """Update time and memory of the first and the last tenth of a long walk."""
    window = max(1, n_updates // 10)
    for dev in devices:
        m = ElevationMap(_cfg(160), device=dev)
        n_variants = 8
        speed = 0.5  # m/s
        frames = [synthetic_frames(n_points, 1, rng)[0] for _ in range(n_variants)]
        times = []
        cpu = []
        rss = []
        t = 0.0
        for k in range(n_updates):
            x = speed * t
            base = frames[k % n_variants]
            pose = base.sensor_pose.copy()
            pose[0, 3] = x
            fr = PointCloudFrame(base.header, base.points, pose, image_shape=base.image_shape)
            state = _robot(x)
            _sync(dev)
            w0, c0 = time.perf_counter(), time.process_time()
            m.update(fr, state, t)
            _sync(dev)
            times.append((time.perf_counter() - w0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
            if k == window - 1 or k == n_updates - 1:
                rss.append(_rss_mb())
            t += 1.0 / 30.0
        case = {"points": frames[0].points.shape[0], "grid": "160x160", "device": dev,
                "updates": n_updates, "speed_m_s": speed}
        method = "footholds" if dev == "cpu" else f"footholds-{dev}"
        first = report.add_stats({**case, "window": f"first {window}"}, method,
                                 "soak_update_time", "ms", times[:window])
        last = report.add_stats({**case, "window": f"last {window}"}, method,
                                "soak_update_time", "ms", times[-window:])
        report.add_ratio(case, "last/first median soak_update_time",
                         last["median"] / first["median"])
        first_c = report.add_stats({**case, "window": f"first {window}"}, method,
                                   "soak_update_cpu_time", "ms", cpu[:window])
        last_c = report.add_stats({**case, "window": f"last {window}"}, method,
                                  "soak_update_cpu_time", "ms", cpu[-window:])
        report.add_ratio(case, "last/first median soak_update_cpu_time",
                         last_c["median"] / first_c["median"])
        report.add_value({**case, "window": f"after first {window}"}, method, "rss", "MB",
                         rss[0])
        report.add_value({**case, "window": "at end"}, method, "rss", "MB", rss[-1])
        report.add_value(case, method, "rss_growth", "MB", rss[-1] - rss[0])
