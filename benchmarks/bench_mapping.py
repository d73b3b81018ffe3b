"""``footholds bench mapping``: per-stage and total latency of the whole pipeline on recordings.

Cases: the built-in recordings ``curb``, ``stairs`` and ``stepping_stones``
(160x90 depth frames, 14 400 points, into the default 4 m map at 0.025 m:
160 x 160 cells), on the CPU and, when present, on CUDA. Frames are read into
memory first, then :class:`mapping_service.pipeline.MappingPipeline` runs
over them as fast as it can; each frame's stages are timed with the wall
clock (``footholds``) and, on the CPU, with the thread's CPU time
(``footholds_cpu``: excludes the time the OS gave other processes, the
fairer figure on a shared machine).

The segmentation stage is then broken into its sub-stages (filters,
steppability, regions, decomposition, footholds) by re-running the public
functions of :mod:`mapping_service.terrain_segmentation`'s chain on the
very grids the pipeline produced, so a miss of the target can be pinned on
one step.

``--live`` adds the end-to-end figure of issue 7 (footholds at >= 30 Hz, p99
<= 50 ms): a service process (``--source pipeline``, which warms its
pipeline up on synthetic frames before it binds), a sensor process
streaming the curb recording at its recorded rate once the service answers
a status request, and this process subscribing. Per newly processed frame
(distinct ``map_stamp_ns``), latency is the first receive time minus the
frame's stamp (set by the sensor when it sent the frame, same machine
clock); sets repeating a stamp (state-triggered and heartbeat
republications) are counted apart, their age is not a latency. The first
second after the first set is the documented warm-up (:data:`LIVE_WARMUP_S`),
left out; nothing else is.

Anchor: the issue's budget, 16 ms median and 33 ms p99 per frame (twice the
paper's 30 Hz); ratios are budget / measured (> 1 meets it).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from typing import Any

import numpy as np

from .common import BenchReport, versions

NAME = "mapping"
HELP = "whole mapping pipeline: per-stage and total latency on the built-in recordings"

__all__ = ["NAME", "HELP", "add_arguments", "run"]

#: Issue 7's per-frame budget (ms): median and p99.
BUDGET_MEDIAN_MS = 16.0
BUDGET_P99_MS = 33.0
RECORDINGS = ("curb", "stairs", "stepping_stones")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=150,
                        help="frames per recording (default 150; the first 10 are warm-up)")
    parser.add_argument("--recordings", default=",".join(RECORDINGS),
                        help="comma-separated built-in recordings")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: a shared 2-core machine)")
    parser.add_argument("--live", action="store_true",
                        help="also the three-process live figure (rate, end-to-end latency)")
    parser.add_argument("--live-seconds", type=float, default=8.0)


def _frames(name: str, n: int) -> list[Any]:
    from datasets.builtin import open_builtin

    out = []
    for fr in open_builtin(name):
        out.append(fr)
        if len(out) >= n:
            break
    return out


def _substages(grids: list[Any]) -> dict[str, list[float]]:
    """Time the segmentation chain's steps on recorded grids (same order as segment_terrain)."""
    from mapping_service.decomposition import (
        FootholdTracker,
        decompose_polygon_detailed,
        make_footholds,
    )
    from mapping_service.filters import apply_filters
    from mapping_service.segmentation import extract_regions, steppability
    from mapping_service.terrain_segmentation import TerrainSegmentationConfig

    cfg = TerrainSegmentationConfig()
    tracker = FootholdTracker(cfg.tracking)
    out: dict[str, list[float]] = {k: [] for k in ("filters", "steppability", "regions",
                                                   "decomposition", "footholds")}
    for grid in grids:
        t0 = time.perf_counter()
        filt = apply_filters(grid.heights, cfg.filters)
        t1 = time.perf_counter()
        step_h = filt.filled if cfg.steppability.step_test_on == "filled" else filt.denoised
        cls = steppability(filt.smoothed, step_h, filt.valid, grid.geometry.resolution_m,
                           cfg.steppability, None)
        t2 = time.perf_counter()
        regs = extract_regions(cls.safe, filt.denoised, grid.geometry, cfg.regions,
                               cls.normal_uv)
        t3 = time.perf_counter()
        polys, planes = [], []
        for reg in regs.regions:
            d = decompose_polygon_detailed(reg.polygon, cfg.decomposition)
            for v in d.convex:
                polys.append(v)
                planes.append((reg.normal, reg.offset))
        t4 = time.perf_counter()
        make_footholds(polys, planes, tracker.assign(polys, planes))
        t5 = time.perf_counter()
        for k, a, b in (("filters", t0, t1), ("steppability", t1, t2), ("regions", t2, t3),
                        ("decomposition", t3, t4), ("footholds", t4, t5)):
            out[k].append(b - a)
    return out


def _run_pipeline(frames: list[Any], device: str, timer: Any) -> tuple[dict[str, list[float]],
                                                                       list[Any]]:
    from mapping_service.pipeline import MappingPipeline, PipelineConfig

    pipe = MappingPipeline(PipelineConfig(device=device), timer=timer)
    lat: dict[str, list[float]] = {}
    grids = []
    for fr in frames:
        out = pipe.process(fr.cloud, fr.state, fr.stamp_ns * 1e-9)
        for k, v in out.latency_s.items():
            lat.setdefault(k, []).append(v)
        if out.segmentation is not None:
            grids.append(out.grid)
    return lat, grids


#: Sets received in the first second after the first newly processed frame are not scored
#: in the live figure (documented warm-up: the map starts empty, and the sensor process is
#: still paging its recording in).
LIVE_WARMUP_S = 1.0


def live_figures(received: list[tuple[int, int, float]], warmup_s: float = LIVE_WARMUP_S
                 ) -> dict[str, Any]:
    """Rate and end-to-end latency of newly processed frames from what a subscriber saw.

    Parameters
    ----------
    received : list of (receive_ns, map_stamp_ns, source_age_s)
        One entry per received ``FootholdSet`` in arrival order; stamps on
        one machine clock (the sensor stamps a frame when it sends it).
    warmup_s : float
        Sets arriving within this long of the first set are left out.

    Returns
    -------
    dict
        ``new_frames`` (distinct map stamps scored), ``rate_hz`` (their rate
        over the stamps' span), ``latency_ms`` (first receive of each stamp
        minus the stamp, per frame), ``republished`` (sets repeating an
        already seen stamp: state-triggered and heartbeat sets, whose age is
        the time since that frame, not a processing latency), and
        ``republished_age_ms``.

    Examples
    --------
    >>> f = live_figures([(10, 0, 0.0), (2_000_000_010, 1_990_000_000, 0.0),
    ...                   (2_040_000_000, 2_000_000_000, 0.0),
    ...                   (2_100_000_000, 2_000_000_000, 0.1)], warmup_s=1.0)
    >>> f["new_frames"], round(f["rate_hz"], 1), f["latency_ms"].round(2).tolist(), f["republished"]
    (2, 100.0, [10.0, 40.0], 1)
    """
    if not received:
        return {"new_frames": 0, "rate_hz": 0.0, "latency_ms": np.zeros(0), "republished": 0,
                "republished_age_ms": np.zeros(0)}
    t_first = received[0][0]
    first: dict[int, int] = {}
    again: list[float] = []
    for t, stamp, age in received:
        if t - t_first < warmup_s * 1e9:
            first.setdefault(stamp, -1)  # seen during the warm-up: not a new frame later
            continue
        if stamp in first:
            again.append(1e3 * age)
        else:
            first[stamp] = t
    scored = sorted(s for s, t in first.items() if t >= 0)
    lat = np.array([(first[s] - s) * 1e-6 for s in scored])
    span = (scored[-1] - scored[0]) * 1e-9 if len(scored) > 1 else 0.0
    return {"new_frames": len(scored), "rate_hz": (len(scored) - 1) / span if span > 0 else 0.0,
            "latency_ms": lat, "republished": len(again),
            "republished_age_ms": np.asarray(again)}


def _wait_ready(req: Any, timeout_s: float) -> Any:
    """The service's status once it answers (it binds after its imports and warm-up)."""
    from foothold_api.errors import TransportError

    end = time.monotonic() + timeout_s
    while True:
        try:
            return req.request("status", timeout_s=1.0)
        except TransportError:
            if time.monotonic() > end:
                raise


def _live(report: BenchReport, seconds: float) -> None:
    from datasets.builtin import builtin_recording
    from foothold_api.transport import (
        ChannelEndpoints,
        FootholdSubscriber,
        RequestClient,
        free_base_port,
    )

    rec = builtin_recording("curb")
    base = f"tcp://127.0.0.1:{free_base_port()}"
    ep = ChannelEndpoints.from_base(base)
    svc = subprocess.Popen([sys.executable, "-m", "mapping_service", "--source", "pipeline",
                            "--bind", base, "--duration-s", str(seconds + 120)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sensor = None
    got: list[tuple[int, int, float]] = []
    before = after = None
    try:
        with FootholdSubscriber(ep.footholds) as sub, RequestClient(ep.request) as req:
            _wait_ready(req, 90.0)  # imports and the pipeline's warm-up, then the sockets
            sensor = subprocess.Popen([sys.executable, "-m", "datasets.cli_stream", str(rec),
                                       "--connect", base, "--rate", "1", "--loop"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            end = None
            while end is None or time.monotonic() < end:
                fs = sub.receive(timeout_s=0.05)
                if fs is None:
                    continue
                got.append((time.monotonic_ns(), fs.map_stamp_ns, fs.source_age_s))
                if end is None:
                    end = time.monotonic() + LIVE_WARMUP_S + seconds
                elif before is None and time.monotonic() > end - seconds:
                    before = req.request("status", timeout_s=5.0, retries=2)
            after = req.request("status", timeout_s=5.0, retries=2)
    finally:
        for p in (sensor, svc):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    case = {"recording": "curb", "mode": "live"}
    fig = live_figures(got)
    report.add_value(case, "footholds", "new_sets_rate", "Hz", fig["rate_hz"])
    report.add_value(case, "footholds", "new_frames_scored", "frames", fig["new_frames"])
    if fig["new_frames"]:
        report.add_stats(case, "footholds", "end_to_end_latency", "ms", fig["latency_ms"])
    report.add_value(case, "footholds", "republished_sets", "sets", fig["republished"])
    if fig["republished"]:
        # Their age is not a latency; counted with the new sets it made the tail (docs).
        report.add_stats(case, "footholds", "republished_set_age", "ms",
                         fig["republished_age_ms"])
        all_ms = np.concatenate([fig["latency_ms"], fig["republished_age_ms"]])
        report.add_stats(case, "footholds", "latency_counting_republished_sets", "ms", all_ms)
    if before is not None and after is not None:
        c0, c1 = before.counters, after.counters
        for key in ("frames_received", "frames_processed", "frames_dropped"):
            k = f"source_{key}"
            report.add_value(case, "service", key, "frames", c1.get(k, 0) - c0.get(k, 0))
        for stage, ms in sorted(after.stage_latency_ms.items()):
            report.add_value(case, "service", f"{stage}_latency_median", "ms", ms)
    report.add_ratio(case, "new_sets_rate / 30 Hz", fig["rate_hz"] / 30.0)
    if fig["new_frames"]:
        report.add_ratio(case, "50 ms budget / end-to-end p99",
                         50.0 / float(np.percentile(fig["latency_ms"], 99)))


def run(args: argparse.Namespace) -> BenchReport:
    import torch

    torch.set_num_threads(max(1, args.threads))
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    names = [n for n in args.recordings.split(",") if n]
    report = BenchReport(NAME, params={
        "frames": args.frames, "warmup_frames": 10, "recordings": names, "devices": devices,
        "torch_threads": torch.get_num_threads(), "map": "4 m at 0.025 m (160 x 160)",
        "cloud": "160 x 90 depth image (14 400 points)",
        "budget_ms": {"median": BUDGET_MEDIAN_MS, "p99": BUDGET_P99_MS},
        "versions": versions("torch", "numpy", "shapely", "gtsam", "cv2"),
    })
    for name in names:
        frames = _frames(name, args.frames)
        for dev in devices:
            clocks = [("footholds", time.perf_counter)]
            if dev == "cpu":
                clocks.append(("footholds_cpu", time.thread_time))
            for method, timer in clocks:
                lat, grids = _run_pipeline(frames, dev, timer)
                case = {"recording": name, "device": dev}
                for stage, v in lat.items():
                    report.add_stats(case, method, f"{stage}_latency", "ms",
                                     np.asarray(v[10:]) * 1e3)
                tot = np.asarray(lat["total"][10:]) * 1e3
                report.add_ratio(case, f"16 ms budget / {method} median total",
                                 BUDGET_MEDIAN_MS / float(np.median(tot)))
                report.add_ratio(case, f"33 ms budget / {method} p99 total",
                                 BUDGET_P99_MS / float(np.percentile(tot, 99)))
                if dev == "cpu" and method == "footholds":
                    for sub_name, v in _substages(grids[10:]).items():
                        report.add_stats(case, "footholds", f"segmentation.{sub_name}_latency",
                                         "ms", np.asarray(v) * 1e3)
    if args.live:
        _live(report, args.live_seconds)
    return report
