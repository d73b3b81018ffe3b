"""``footholds bench mapping``: per-stage and total latency of the whole pipeline on recordings.

Cases: the built-in recordings ``curb``, ``stairs`` and ``stepping_stones``
(160x90 depth frames, 14 400 points, into the default 4 m map at 0.025 m:
160 x 160 cells), on the CPU and, when present, on CUDA. Frames are read into
memory first, then :class:`mapping_service.pipeline.MappingPipeline` runs
over them as fast as it can; each frame's stages are timed with the wall
clock (``footholds``) and, on the CPU, with the thread's CPU time
(``footholds_cpu``: excludes the time the OS gave other processes, the
fairer figure on a shared machine).

Telling the pipeline's own slow frames from the machine's: the recording is
run ``--passes`` times (default 3), each pass with a fresh pipeline in the
same process (every pass gives the same footholds: checked, ``params``
``passes_identical``). Around every timed frame the thread's CPU time
(``time.thread_time``), its resource usage (``getrusage(RUSAGE_THREAD)``:
user and system time, minor page faults, involuntary context switches) and
the host's steal time (``/proc/stat`` ticks) are recorded. A frame's least
total over the passes (``footholds_least_of_N``) is what the pipeline itself
needs for it: a frame that is slow in every pass is algorithmic (a recentring,
a long ray march, a large region's buffer), one that is fast in another pass
was slowed by the machine. Slow frames (total above twice the recording's
median) are counted by kind: ``preempted`` (an involuntary context switch
and wall time at least 2 ms above the thread's CPU time: the OS ran
something else), ``cpu_inflated`` (thread CPU time itself at least twice
the frame's least: the same instructions took longer on the CPU, which on
this virtual machine happens with no switch and no steal tick, from the
host), and ``algorithmic`` (the frame's least is at least half its slow
time). The ``SLOW_FRAMES_KEPT`` slowest frames are listed in
``params.slow_frames`` with their figures. A fixed deterministic workload
(``params.machine_probe``, ``MACHINE_PROBE_CALLS`` calls of a few ms) is
timed the same way just before each recording's passes: its share of calls
over twice its median is the machine's own rate of such slowdowns at that
moment.

The first pass is the headline (``footholds``, comparable with earlier
rounds); ``footholds_all_passes`` pools every pass.

The segmentation stage is then broken into its sub-stages (filters,
steppability, regions, decomposition, footholds) by re-running the public
functions of :mod:`mapping_service.terrain_segmentation`'s chain on the
very grids the pipeline produced, so a miss of the target can be pinned on
one step.

``--live`` adds the end-to-end figure of issue 7 (footholds at >= 30 Hz, p99
<= 50 ms): a service process (``--source pipeline``, which warms its
pipeline up on synthetic frames before it binds; with
``--live-realtime-priority N`` under SCHED_FIFO), a sensor process
streaming the curb recording at its recorded rate once the service answers
a status request, and this process subscribing. Per newly processed frame
(distinct ``map_stamp_ns``), latency is the first receive time minus the
frame's stamp (set by the sensor when it sent the frame, same machine
clock); sets repeating a stamp (state-triggered and heartbeat
republications) are counted apart, their age is not a latency. The first
second after the first set is the documented warm-up (:data:`LIVE_WARMUP_S`),
left out; nothing else is. Each process's CPU share over the scored window
(``cpu_share`` of ``service``, ``sensor``, ``subscriber``: this process) and
the load average before and after (``params.live_load_average_1min``) say
what the three processes spent and how busy the machine was.

Anchor: the issue's budget, 16 ms median and 33 ms p99 per frame (twice the
paper's 30 Hz); ratios are budget / measured (> 1 meets it).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from typing import Any

import numpy as np

from .common import THREAD_RUSAGE, BenchReport, steal_ticks, versions

NAME = "mapping"
HELP = "whole mapping pipeline: per-stage and total latency on the built-in recordings"

__all__ = ["NAME", "HELP", "add_arguments", "run"]

#: Issue 7's per-frame budget (ms): median and p99.
BUDGET_MEDIAN_MS = 16.0
BUDGET_P99_MS = 33.0
RECORDINGS = ("curb", "stairs", "stepping_stones")
#: Warm-up frames left out of every figure (first-use allocations, compiled kernels' loading).
WARMUP_FRAMES = 10
#: Slowest frames per recording listed in ``params.slow_frames``.
SLOW_FRAMES_KEPT = 8
#: A slow frame's total exceeds this many times the recording's median total.
SLOW_FACTOR = 2.0
#: Calls of the fixed workload of the machine probe.
MACHINE_PROBE_CALLS = 200


def _usage() -> tuple[float, float, int, int, int]:
    """(user s, system s, minor faults, involuntary switches, steal ticks) of this thread."""
    r = resource.getrusage(THREAD_RUSAGE)
    return r.ru_utime, r.ru_stime, r.ru_minflt, r.ru_nivcsw, steal_ticks()


def _timed_call(fn: Any) -> tuple[Any, dict[str, Any]]:
    """``fn()`` with its wall and thread CPU time (ms) and resource usage over the call."""
    u0 = _usage()
    c0 = time.thread_time()
    w0 = time.perf_counter()
    out = fn()
    w1 = time.perf_counter()
    c1 = time.thread_time()
    u1 = _usage()
    steal = u1[4] - u0[4] if min(u0[4], u1[4]) >= 0 else -1
    return out, {"wall_ms": (w1 - w0) * 1e3, "thread_cpu_ms": (c1 - c0) * 1e3,
                 "user_ms": (u1[0] - u0[0]) * 1e3, "system_ms": (u1[1] - u0[1]) * 1e3,
                 "minor_faults": u1[2] - u0[2], "involuntary_switches": u1[3] - u0[3],
                 "steal_ticks": steal}


def machine_probe(calls: int = MACHINE_PROBE_CALLS) -> dict[str, Any]:
    """Time a fixed deterministic workload (sorts and a Python loop, a few ms) ``calls`` times.

    Returns
    -------
    dict
        ``median_ms`` / ``p99_ms`` / ``max_ms`` of wall time and of thread
        CPU time, ``share_over_2x_median`` (wall), ``slow_calls_with_switch``
        and ``slow_calls_with_steal`` (of the calls over twice the median).
    """
    a = np.random.default_rng(0).random(20_000)

    def work() -> float:
        s = 0.0
        for _ in range(20):
            s += float(np.sort(a)[0])
        x = 0
        for i in range(30_000):
            x += i
        return s + x

    rows = [_timed_call(work)[1] for _ in range(max(1, calls))]
    w = np.array([r["wall_ms"] for r in rows])
    c = np.array([r["thread_cpu_ms"] for r in rows])
    slow = [r for r in rows if r["wall_ms"] > SLOW_FACTOR * float(np.median(w))]
    return {"calls": len(rows), "median_ms": float(np.median(w)),
            "p99_ms": float(np.percentile(w, 99)), "max_ms": float(w.max()),
            "thread_cpu_median_ms": float(np.median(c)),
            "thread_cpu_max_ms": float(c.max()),
            "share_over_2x_median": len(slow) / len(rows),
            "slow_calls_with_switch": sum(r["involuntary_switches"] > 0 for r in slow),
            "slow_calls_with_steal": sum(r["steal_ticks"] > 0 for r in slow)}


def classify_slow_frames(passes: list[list[dict[str, Any]]], warmup: int = WARMUP_FRAMES,
                         factor: float = SLOW_FACTOR) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Per-frame least total over the passes, and the slow frames with their kind.

    Parameters
    ----------
    passes : list of list of dict
        One list per pass, one dict per frame with ``wall_ms``,
        ``thread_cpu_ms``, ``involuntary_switches`` (and any other figures,
        copied to the output) and ``stages_ms`` (dict stage -> ms).
    warmup : int
        Leading frames of each pass left out.
    factor : float
        A frame is slow when its wall total exceeds ``factor`` times the
        median total of all passes.

    Returns
    -------
    least_ms : ndarray, shape (n_frames - warmup,)
        Each frame's least wall total over the passes (ms).
    slow : list of dict
        Per slow frame (slowest first): ``pass``, ``frame``, its figures,
        ``least_ms``, ``slowest_stage``, ``preempted``, ``cpu_inflated``
        and ``verdict`` (``"algorithmic"`` when ``least_ms`` is at least
        half its wall time, else ``"machine"``).

    Examples
    --------
    >>> def fr(w, c, n=0):
    ...     return {"wall_ms": w, "thread_cpu_ms": c, "involuntary_switches": n,
    ...             "stages_ms": {"segmentation": w}}
    >>> least, slow = classify_slow_frames([[fr(10, 10), fr(40, 40), fr(10, 10), fr(30, 30)],
    ...                                     [fr(10, 10), fr(10, 10), fr(10, 10), fr(31, 31)],
    ...                                     [fr(50, 10, 3), fr(10, 10), fr(10, 10), fr(29, 29)]],
    ...                                    warmup=0)
    >>> least.tolist()
    [10.0, 10.0, 10.0, 29.0]
    >>> [(s["pass"], s["frame"], s["verdict"], s["preempted"], s["cpu_inflated"]) for s in slow]
    ... # doctest: +NORMALIZE_WHITESPACE
    [(2, 0, 'machine', True, False), (0, 1, 'machine', False, True),
     (1, 3, 'algorithmic', False, False), (0, 3, 'algorithmic', False, False),
     (2, 3, 'algorithmic', False, False)]
    """
    wall = np.array([[f["wall_ms"] for f in p[warmup:]] for p in passes], dtype=np.float64)
    least = wall.min(axis=0)
    least_cpu = np.array([[f["thread_cpu_ms"] for f in p[warmup:]] for p in passes]).min(axis=0)
    limit = factor * float(np.median(wall))
    slow = []
    for ip, p in enumerate(passes):
        for k, f in enumerate(p[warmup:]):
            if f["wall_ms"] <= limit:
                continue
            row = {key: v for key, v in f.items() if key != "stages_ms"}
            stages = {key: v for key, v in f["stages_ms"].items() if key != "total"}
            row.update({
                "pass": ip, "frame": k + warmup, "least_ms": float(least[k]),
                "stages_ms": stages, "slowest_stage": max(stages, key=stages.__getitem__),
                "preempted": bool(f["involuntary_switches"] > 0
                                  and f["wall_ms"] - f["thread_cpu_ms"] >= 2.0),
                "cpu_inflated": bool(f["thread_cpu_ms"] >= 2.0 * least_cpu[k]),
                "verdict": "algorithmic" if least[k] >= 0.5 * f["wall_ms"] else "machine",
            })
            slow.append(row)
    slow.sort(key=lambda r: -r["wall_ms"])
    return least, slow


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
    parser.add_argument("--live-realtime-priority", type=int, default=0, metavar="N",
                        help="run the live service with `footholds map --realtime-priority N` "
                             "(SCHED_FIFO; needs root or CAP_SYS_NICE); 0: the normal "
                             "scheduler (default, the headline setup)")
    parser.add_argument("--passes", type=int, default=3,
                        help="runs over each recording in this process (default 3): a frame's "
                             "least total over them tells its own cost from the machine's")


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


def _run_pipeline(frames: list[Any], device: str, timer: Any
                  ) -> tuple[dict[str, list[float]], list[Any], list[dict[str, Any]], list[Any]]:
    """One pass: stage latencies (s), grids, per-frame figures (:func:`_timed_call`), outputs."""
    from mapping_service.pipeline import MappingPipeline, PipelineConfig

    pipe = MappingPipeline(PipelineConfig(device=device), timer=timer)
    lat: dict[str, list[float]] = {}
    grids = []
    rows: list[dict[str, Any]] = []
    outputs: list[Any] = []
    for fr in frames:
        out, row = _timed_call(lambda fr=fr: pipe.process(fr.cloud, fr.state,
                                                          fr.stamp_ns * 1e-9))
        row["stages_ms"] = {k: v * 1e3 for k, v in out.latency_s.items()}
        rows.append(row)
        for k, v in out.latency_s.items():
            lat.setdefault(k, []).append(v)
        if out.segmentation is not None:
            grids.append(out.grid)
        outputs.append([(f.foothold_id, f.vertices.tobytes()) for f in out.footholds])
    return lat, grids, rows, outputs


def _add_slow_frames(report: BenchReport, case: dict[str, Any], name: str,
                     passes: list[list[dict[str, Any]]]) -> None:
    least, slow = classify_slow_frames(passes)
    n = len(passes)
    report.add_stats(case, f"footholds_least_of_{n}", "total_latency", "ms", least)
    report.add_ratio(case, f"33 ms budget / footholds_least_of_{n} p99 total",
                     BUDGET_P99_MS / float(np.percentile(least, 99)))
    frames = [f for p in passes for f in p[WARMUP_FRAMES:]]
    report.add_stats(case, "footholds_all_passes", "total_latency", "ms",
                     [f["wall_ms"] for f in frames])
    report.add_stats(case, "footholds_all_passes", "thread_cpu_time", "ms",
                     [f["thread_cpu_ms"] for f in frames])
    report.add_value(case, "footholds_all_passes", "frames", "1", len(frames))
    report.add_value(case, "footholds_all_passes", "frames_with_involuntary_switch", "1",
                     sum(f["involuntary_switches"] > 0 for f in frames))
    report.add_value(case, "footholds_all_passes", "steal_ticks_during_frames", "1",
                     sum(max(f["steal_ticks"], 0) for f in frames))
    report.add_value(case, "footholds_all_passes", "slow_frames", "1", len(slow))
    over = [f for f in frames if f["wall_ms"] > BUDGET_P99_MS]
    report.add_value(case, "footholds_all_passes", "frames_over_33ms", "1", len(over))
    # Frames over the p99 budget in every pass: the pipeline's own misses of it.
    report.add_value(case, f"footholds_least_of_{n}", "frames_over_33ms", "1",
                     int(np.count_nonzero(least > BUDGET_P99_MS)))
    for kind in ("preempted", "cpu_inflated"):
        report.add_value(case, "footholds_all_passes", f"slow_frames_{kind}", "1",
                         sum(bool(r[kind]) for r in slow))
    for verdict in ("algorithmic", "machine"):
        report.add_value(case, "footholds_all_passes", f"slow_frames_{verdict}", "1",
                         sum(r["verdict"] == verdict for r in slow))
    report.params.setdefault("slow_frames", {})[name] = slow[:SLOW_FRAMES_KEPT]


#: Sets received in the first second after the first newly processed frame are not scored
#: in the live figure (documented warm-up: the map starts empty, and the sensor process is
#: still paging its recording in).
LIVE_WARMUP_S = 1.0
#: Issue 7's live budget: end-to-end p99 (ms); the sensor's frame period at 30 Hz (ms).
LIVE_BUDGET_P99_MS = 50.0
LIVE_FRAME_PERIOD_MS = 1e3 / 30.0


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


def process_cpu_s(pid: int) -> float | None:
    """User plus system CPU seconds of process ``pid`` so far (``/proc``), None where unreadable.

    >>> import os
    >>> v = process_cpu_s(os.getpid())
    >>> v is None or v >= 0.0
    True
    """
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _cpu_snapshot(pids: dict[str, int]) -> tuple[float, dict[str, float | None]]:
    """(monotonic s, CPU s per process name); ``"subscriber"`` is this process."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    out: dict[str, float | None] = {k: process_cpu_s(v) for k, v in pids.items()}
    out["subscriber"] = r.ru_utime + r.ru_stime
    return time.monotonic(), out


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


def live_breakdown(received: list[tuple[int, int, float]],
                   stages: dict[int, tuple[float, float]],
                   warmup_s: float = LIVE_WARMUP_S) -> dict[str, np.ndarray]:
    """Each scored frame's end-to-end latency split into waiting, processing and delivery.

    Parameters
    ----------
    received : list of (receive_ns, map_stamp_ns, source_age_s)
        As for :func:`live_figures`.
    stages : dict map_stamp_ns -> (input_age_s, total_s)
        From the first set of each frame (its ``stage_latency_s``): how long
        the frame had waited when the service started on it (in the socket
        and behind the frame before), and the pipeline's total on it.
    warmup_s : float

    Returns
    -------
    dict of ndarray (ms), one entry per scored frame with known stages
        ``latency``, ``waiting`` (input age), ``processing`` (pipeline
        total) and ``delivery`` (the rest: publication, transport, the
        subscriber's wake-up).

    Examples
    --------
    >>> ms = 1_000_000
    >>> b = live_breakdown([(0, 0, 0.0), (1_030 * ms, 1_000 * ms, 0.0)],
    ...                    {1_000 * ms: (0.004, 0.020)}, warmup_s=1.0)
    >>> [float(b[k][0]) for k in ("latency", "waiting", "processing", "delivery")]
    [30.0, 4.0, 20.0, 6.0]
    """
    t_first = received[0][0] if received else 0
    first: dict[int, int] = {}
    for t, stamp, _ in received:
        if t - t_first < warmup_s * 1e9:
            first.setdefault(stamp, -1)
        else:
            first.setdefault(stamp, t)
    rows = [((first[s] - s) * 1e-6, 1e3 * stages[s][0], 1e3 * stages[s][1])
            for s in sorted(first) if first[s] >= 0 and s in stages]
    a = np.array(rows, dtype=np.float64).reshape(-1, 3)
    return {"latency": a[:, 0], "waiting": a[:, 1], "processing": a[:, 2],
            "delivery": a[:, 0] - a[:, 1] - a[:, 2]}


def _add_live_breakdown(report: BenchReport, case: dict[str, Any],
                        got: list[tuple[int, int, float]],
                        stages: dict[int, tuple[float, float]]) -> None:
    b = live_breakdown(got, stages)
    if not b["latency"].size:
        return
    for part in ("waiting", "processing", "delivery"):
        report.add_stats(case, "footholds", f"end_to_end.{part}", "ms", b[part])
    late = b["latency"] > LIVE_BUDGET_P99_MS
    report.add_value(case, "footholds", "frames_over_50ms", "frames", int(late.sum()))
    # What made a late frame late: its own processing over a frame period, or the wait
    # behind the frame before it (which was processed slowly).
    slow_proc = b["processing"] > LIVE_FRAME_PERIOD_MS
    report.add_value(case, "footholds", "frames_over_50ms_slow_processing", "frames",
                     int((late & slow_proc).sum()))
    report.add_value(case, "footholds", "frames_over_50ms_waiting", "frames",
                     int((late & ~slow_proc & (b["waiting"] > LIVE_FRAME_PERIOD_MS / 2)).sum()))
    report.params["live_late_frames"] = [
        {k: float(b[k][i]) for k in ("latency", "waiting", "processing", "delivery")}
        for i in np.flatnonzero(late)[:SLOW_FRAMES_KEPT].tolist()]


def _live(report: BenchReport, seconds: float, realtime_priority: int = 0) -> None:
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
                            "--bind", base, "--duration-s", str(seconds + 120),
                            "--realtime-priority", str(realtime_priority)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sensor = None
    got: list[tuple[int, int, float]] = []
    stages: dict[int, tuple[float, float]] = {}  # map stamp -> (input age, processing) in s
    before = after = None
    cpu0 = cpu1 = None
    load = [os.getloadavg()[0]]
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
                sl = fs.stage_latency_s
                if fs.map_stamp_ns not in stages and "total" in sl:
                    stages[fs.map_stamp_ns] = (float(sl.get("input_age", 0.0)),
                                               float(sl["total"]))
                if end is None:
                    end = time.monotonic() + LIVE_WARMUP_S + seconds
                elif before is None and time.monotonic() > end - seconds:
                    cpu0 = _cpu_snapshot({"service": svc.pid, "sensor": sensor.pid})
                    before = req.request("status", timeout_s=5.0, retries=2)
            cpu1 = _cpu_snapshot({"service": svc.pid, "sensor": sensor.pid})
            after = req.request("status", timeout_s=5.0, retries=2)
            load.append(os.getloadavg()[0])
    finally:
        for p in (sensor, svc):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    case = {"recording": "curb", "mode": "live"}
    report.params["live_load_average_1min"] = load
    if cpu0 is not None and cpu1 is not None and cpu1[0] > cpu0[0]:
        # Each process's CPU over the scored window, % of one core (the pipeline's own work
        # is most of the service's; the sensor and this subscriber share the cores with it).
        for proc, c in cpu1[1].items():
            c0 = cpu0[1].get(proc)
            if c is not None and c0 is not None:
                report.add_value(case, proc, "cpu_share", "% of a core",
                                 100.0 * (c - c0) / (cpu1[0] - cpu0[0]))
    fig = live_figures(got)
    report.add_value(case, "footholds", "new_sets_rate", "Hz", fig["rate_hz"])
    report.add_value(case, "footholds", "new_frames_scored", "frames", fig["new_frames"])
    if fig["new_frames"]:
        report.add_stats(case, "footholds", "end_to_end_latency", "ms", fig["latency_ms"])
    _add_live_breakdown(report, case, got, stages)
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
                         LIVE_BUDGET_P99_MS / float(np.percentile(fig["latency_ms"], 99)))


def _add_stage_stats(report: BenchReport, case: dict[str, Any], method: str,
                     lat: dict[str, list[float]]) -> None:
    for stage, v in lat.items():
        report.add_stats(case, method, f"{stage}_latency", "ms",
                         np.asarray(v[WARMUP_FRAMES:]) * 1e3)
    tot = np.asarray(lat["total"][WARMUP_FRAMES:]) * 1e3
    report.add_ratio(case, f"16 ms budget / {method} median total",
                     BUDGET_MEDIAN_MS / float(np.median(tot)))
    report.add_ratio(case, f"33 ms budget / {method} p99 total",
                     BUDGET_P99_MS / float(np.percentile(tot, 99)))


def run(args: argparse.Namespace) -> BenchReport:
    import torch

    torch.set_num_threads(max(1, args.threads))
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    names = [n for n in args.recordings.split(",") if n]
    report = BenchReport(NAME, params={
        "frames": args.frames, "warmup_frames": WARMUP_FRAMES, "passes": max(1, args.passes),
        "slow_frame_factor": SLOW_FACTOR, "recordings": names, "devices": devices,
        "torch_threads": torch.get_num_threads(), "map": "4 m at 0.025 m (160 x 160)",
        "cloud": "160 x 90 depth image (14 400 points)",
        "budget_ms": {"median": BUDGET_MEDIAN_MS, "p99": BUDGET_P99_MS},
        "versions": versions("torch", "numpy", "shapely", "gtsam", "cv2"),
    })
    identical: dict[str, bool] = {}
    for name in names:
        frames = _frames(name, args.frames)
        report.params.setdefault("machine_probe", {})[name] = machine_probe()
        for dev in devices:
            case = {"recording": name, "device": dev}
            passes: list[list[dict[str, Any]]] = []
            first_out = None
            for ip in range(max(1, args.passes)):
                lat, grids, rows, outs = _run_pipeline(frames, dev, time.perf_counter)
                passes.append(rows)
                if ip == 0:
                    first_out = outs
                    _add_stage_stats(report, case, "footholds", lat)
                    for sub_name, v in _substages(grids[WARMUP_FRAMES:]).items():
                        report.add_stats(case, "footholds", f"segmentation.{sub_name}_latency",
                                         "ms", np.asarray(v) * 1e3)
                identical[f"{name}/{dev}"] = (identical.get(f"{name}/{dev}", True)
                                              and outs == first_out)
            if dev == "cpu":
                lat, _, _, _ = _run_pipeline(frames, dev, time.thread_time)
                _add_stage_stats(report, case, "footholds_cpu", lat)
            _add_slow_frames(report, case, name, passes)
    report.params["passes_identical"] = identical
    if args.live:
        report.params["live_realtime_priority"] = args.live_realtime_priority
        _live(report, args.live_seconds, args.live_realtime_priority)
    return report
