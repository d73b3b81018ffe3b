"""``footholds bench mapping`` on a few frames: the report has every stage, sub-stage and ratio."""

from __future__ import annotations

import argparse

import numpy as np
import pytest


@pytest.mark.slow
def test_bench_mapping_report_shape() -> None:
    from footholds_benchmarks.bench_mapping import BUDGET_MEDIAN_MS, add_arguments, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--frames", "14", "--recordings", "curb"])
    import torch

    threads = torch.get_num_threads()
    try:
        rep = run(args)
    finally:
        torch.set_num_threads(threads)  # the benchmark sets it for its process
    rows = {(r["method"], r["metric"]): r for r in rep.results}
    for stage in ("drift", "map_update", "snapshot", "segmentation", "total"):
        assert rows[("footholds", f"{stage}_latency")]["n"] == 4  # 14 frames less 10 warm-up
        assert ("footholds_cpu", f"{stage}_latency") in rows
    for sub in ("filters", "steppability", "regions", "decomposition", "footholds"):
        assert rows[("footholds", f"segmentation.{sub}_latency")]["median"] > 0.0
    tot = rows[("footholds", "total_latency")]
    assert tot["median"] >= rows[("footholds", "segmentation_latency")]["median"]
    ratio = next(q for q in rep.ratios if q["name"] == "16 ms budget / footholds median total")
    assert ratio["value"] == pytest.approx(BUDGET_MEDIAN_MS / tot["median"])
    js = rep.to_json()
    assert js["benchmark"] == "mapping" and js["params"]["torch_threads"] == 1
    # Three passes over the same frames give the same footholds; each frame's least total is
    # at most its first-pass total, and every slow frame listed has a verdict. The least is
    # taken over the wall time of the whole call (the pipeline's own total plus the call's
    # overhead, tens of microseconds), ``tot`` is the pipeline's own total: hence the 1 ms.
    assert js["params"]["passes_identical"] == {"curb/cpu": True}
    least = rows[("footholds_least_of_3", "total_latency")]
    assert least["n"] == 4 and least["max"] <= tot["max"] + 1.0
    assert least["median"] <= tot["median"] + 1.0
    assert rows[("footholds_all_passes", "frames")]["value"] == 12
    n_least_over = rows[("footholds_least_of_3", "frames_over_33ms")]["value"]
    assert n_least_over <= rows[("footholds_all_passes", "frames_over_33ms")]["value"] / 3
    n_slow = rows[("footholds_all_passes", "slow_frames")]["value"]
    assert (rows[("footholds_all_passes", "slow_frames_algorithmic")]["value"]
            + rows[("footholds_all_passes", "slow_frames_machine")]["value"]) == n_slow
    assert len(js["params"]["slow_frames"]["curb"]) == min(n_slow, 8)
    probe = js["params"]["machine_probe"]["curb"]
    assert probe["calls"] == 200 and 0.0 < probe["median_ms"] <= probe["max_ms"]


def _frame(wall: float, cpu: float, switches: int = 0) -> dict[str, object]:
    return {"wall_ms": wall, "thread_cpu_ms": cpu, "involuntary_switches": switches,
            "minor_faults": 0, "steal_ticks": 0,
            "stages_ms": {"map_update": 0.25 * wall, "segmentation": 0.75 * wall,
                          "total": wall}}


def test_classify_slow_frames_tells_algorithmic_from_machine() -> None:
    from footholds_benchmarks.bench_mapping import classify_slow_frames

    rng = np.random.default_rng(3)
    base = rng.uniform(8.0, 12.0, 30)
    base[17] = 40.0  # a frame that is slow in every pass: the pipeline's own cost
    passes = [[_frame(float(b), float(b)) for b in base] for _ in range(3)]
    passes[1][5] = _frame(60.0, 9.0, switches=4)  # off the CPU: preempted
    passes[2][9] = _frame(45.0, 44.0)  # on the CPU, no switch: the instructions ran slower
    least, slow = classify_slow_frames(passes, warmup=2)
    expected = base[2:].copy()
    assert least == pytest.approx(expected)  # the modified frames keep their fast passes
    got = {(r["pass"], r["frame"]): r for r in slow}
    assert set(got) == {(0, 17), (1, 17), (2, 17), (1, 5), (2, 9)}
    assert [r["wall_ms"] for r in slow] == sorted((r["wall_ms"] for r in slow), reverse=True)
    for ip in range(3):
        r = got[(ip, 17)]
        assert r["verdict"] == "algorithmic" and not r["preempted"] and not r["cpu_inflated"]
        assert r["least_ms"] == 40.0 and r["slowest_stage"] == "segmentation"
    assert got[(1, 5)]["verdict"] == "machine" and got[(1, 5)]["preempted"]
    assert not got[(1, 5)]["cpu_inflated"]
    assert got[(2, 9)]["verdict"] == "machine" and got[(2, 9)]["cpu_inflated"]
    assert not got[(2, 9)]["preempted"]
    assert "stages_ms" in got[(2, 9)] and "total" not in got[(2, 9)]["stages_ms"]


def test_live_figures_count_each_processed_frame_once() -> None:
    from footholds_benchmarks.bench_mapping import live_figures

    ms = 1_000_000
    t0 = 5_000 * ms
    # (receive, map stamp, age): 50 frames 30 ms apart, each received 12 ms after its stamp
    # and republished twice (a state-triggered set 5 ms later, a heartbeat 200 ms later).
    got = []
    for k in range(50):
        stamp = t0 + 30 * ms * k
        got.append((stamp + 12 * ms, stamp, 0.012))
        got.append((stamp + 17 * ms, stamp, 0.017))
    got.append((got[-1][0] + 200 * ms, got[-1][1], 0.229))
    got.sort()
    f = live_figures(got, warmup_s=0.3)
    # Frames whose first set arrived in the first 0.3 s are warm-up: 0.3 / 0.03 = 10 of them.
    assert f["new_frames"] == 40
    assert f["rate_hz"] == pytest.approx(1e3 / 30)
    assert f["latency_ms"] == pytest.approx(np.full(40, 12.0))
    assert f["republished"] == 41
    assert float(f["republished_age_ms"].max()) == pytest.approx(229.0)
    empty = live_figures([])
    assert empty["new_frames"] == 0 and empty["rate_hz"] == 0.0


def test_live_breakdown_splits_each_scored_frame() -> None:
    from footholds_benchmarks.bench_mapping import live_breakdown

    ms = 1_000_000
    rng = np.random.default_rng(5)
    got, stages, want = [], {}, []
    for k in range(40):
        stamp = 10_000 * ms + 33 * ms * k
        wait, proc, deliver = rng.uniform(1, 20), rng.uniform(5, 60), rng.uniform(0.2, 3)
        t = stamp + int(round((wait + proc + deliver) * ms))
        got.append((t, stamp, 0.0))
        got.append((t + 4 * ms, stamp, 0.004))  # a republication: not a second frame
        stages[stamp] = (wait * 1e-3, proc * 1e-3)
        want.append((wait, proc, deliver))
    got.sort()
    b = live_breakdown(got, stages, warmup_s=0.0)
    w = np.array(want)
    assert b["waiting"] == pytest.approx(w[:, 0])
    assert b["processing"] == pytest.approx(w[:, 1])
    assert b["delivery"] == pytest.approx(w[:, 2], abs=1e-6)
    assert b["latency"] == pytest.approx(w.sum(axis=1), abs=1e-6)
    # The warm-up leaves out the frames live_figures leaves out (first set within 0.1 s).
    from footholds_benchmarks.bench_mapping import live_figures

    cut = live_breakdown(got, stages, warmup_s=0.1)["latency"]
    ref = live_figures(got, warmup_s=0.1)["latency_ms"]
    assert 30 <= cut.size < 40 and cut == pytest.approx(ref)
    assert live_breakdown([], {})["latency"].size == 0


def test_process_cpu_s_matches_getrusage() -> None:
    import os
    import resource

    from footholds_benchmarks.bench_mapping import process_cpu_s

    x = 0
    for i in range(2_000_000):  # some CPU time on this process's clock
        x += i
    r = resource.getrusage(resource.RUSAGE_SELF)
    got = process_cpu_s(os.getpid())
    assert got is not None
    # /proc counts in clock ticks (1/100 s), getrusage in microseconds: two ticks apart at most.
    assert abs(got - (r.ru_utime + r.ru_stime)) <= 2.0 / os.sysconf("SC_CLK_TCK") + 1e-9
    assert got > 0.0 and x > 0
    assert process_cpu_s(2**22 + 12345) is None  # above the kernel's largest pid
