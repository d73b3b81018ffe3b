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
