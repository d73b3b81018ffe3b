"""``footholds bench mapping`` on a few frames: the report has every stage, sub-stage and ratio."""

from __future__ import annotations

import argparse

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
