"""End to end: the pipeline on a short simulated recording, scored against its true terrain."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest

from datasets.evaluate import FrameRecord, evaluate_dataset, evaluate_frames, summarize
from datasets.readers import RosbagReader
from datasets.report import summary_table, target_verdicts, write_report
from datasets.sim_recording import RecordingConfig, record_simulation


@pytest.fixture(scope="module")
def curb_recording(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A 2.7 s walk toward the 9 cm curb (1.5 m ahead): camera noise and drift on."""
    out = tmp_path_factory.mktemp("eval") / "curb-short"
    record_simulation(out, RecordingConfig(terrain="curb", seconds=2.7, seed=3))
    return out


@pytest.fixture(scope="module")
def curb_eval(curb_recording: pathlib.Path):  # type: ignore[no-untyped-def]
    return evaluate_dataset(str(curb_recording))


@pytest.mark.slow
def test_short_curb_recording_meets_thresholds_near_the_targets(  # type: ignore[no-untyped-def]
        curb_eval) -> None:
    s = curb_eval.summary
    assert s["frames"] == 90 and s["frames_scored"] == 80
    # Issue 7 targets: precision 0.98, coverage 0.75, RMSE 1.5 cm, mask IoU 0.95.
    assert s["safe_precision"] >= 0.97
    assert s["coverage_recall"] >= 0.6
    lost = (s["coverage_lost_unsafe"] + s["coverage_lost_outside_polygons"]
            + s["coverage_lost_in_polygons"])
    assert lost == pytest.approx(1.0 - s["coverage_recall"], abs=1e-9)
    assert s["height_rmse_m"] <= 0.015
    assert s["safe_mask_iou_mean"] >= 0.93
    assert s["void_area_share"] == pytest.approx(0.0, abs=1e-9)
    assert s["area_outside_polygons_share"] <= 1e-6
    assert 0.8 <= s["height_within_2sigma"] <= 1.0
    assert s["footholds_per_frame_min"] >= 1
    assert s["max_normal_error_deg"] < 5.0
    # Pooled numbers are the frame sums, recomputed here from the records.
    rs = [r for r in curb_eval.frames[10:] if r.scored]
    n = sum(r.height_n for r in rs)
    assert s["height_rmse_m"] == pytest.approx(math.sqrt(sum(r.height_sq_sum for r in rs) / n))
    # The edge band and the interior split the same cells: their mean squares recombine.
    share = s["height_near_edge_share"]
    assert 0.0 < share < 0.5
    assert s["height_rmse_m"] ** 2 == pytest.approx(
        share * s["height_rmse_near_edge_m"] ** 2 + (1 - share) * s["height_rmse_interior_m"] ** 2)
    # The 5 mm edge margin only moves cells out of the score.
    assert s["height_scored_share_of_strict"] <= 1.0
    assert s["height_rmse_strict_m"] <= 0.02
    assert s["safe_precision"] == pytest.approx(
        sum(r.safe_area_m2 for r in rs) / sum(r.foothold_area_m2 for r in rs))
    # Both levels of the curb are found once the camera has seen them.
    last = curb_eval.pictures[-1]
    heights = {round(float(np.median(f.vertices[:, 2] + last.T_world_odom[2, 3])), 2)
               for f in last.footholds}
    assert any(abs(h) < 0.015 for h in heights) and any(abs(h - 0.09) < 0.015 for h in heights)


@pytest.mark.slow
def test_latency_and_drift_are_recorded(curb_eval) -> None:  # type: ignore[no-untyped-def]
    s = curb_eval.summary
    for st in ("drift", "map_update", "snapshot", "segmentation", "total"):
        assert s[f"latency_{st}_median_ms"] > 0.0
        assert s[f"latency_{st}_p99_ms"] >= s[f"latency_{st}_median_ms"]
    assert s["latency_total_median_ms"] >= s["latency_segmentation_median_ms"]
    # The recording drifts upward at touchdowns; the corrector's offset follows it.
    assert abs(s["drift_final_error_m"]) < 0.02
    offsets = [r.drift_offset_m for r in curb_eval.frames]
    assert max(offsets) > 0.0


@pytest.mark.slow
def test_same_recording_same_scores(  # type: ignore[no-untyped-def]
        curb_recording: pathlib.Path, curb_eval) -> None:
    again = evaluate_frames(RosbagReader(curb_recording), name="again", max_frames=40)
    for a, b in zip(again.frames, curb_eval.frames[:40], strict=True):
        assert a.n_footholds == b.n_footholds
        assert a.height_sq_sum == pytest.approx(b.height_sq_sum, rel=1e-9, abs=1e-15)
        assert a.safe_area_m2 == pytest.approx(b.safe_area_m2, rel=1e-9, abs=1e-15)


@pytest.mark.slow
def test_report_files(curb_eval, tmp_path: pathlib.Path) -> None:  # type: ignore[no-untyped-def]
    md = write_report([curb_eval], tmp_path / "rep")
    sub = tmp_path / "rep" / curb_eval.name
    assert md.is_file() and (sub / "frames.csv").is_file()
    assert (sub / "latency.png").stat().st_size > 1000 and (sub / "iou.png").is_file()
    pngs = sorted(sub.glob("frame_*.png"))
    assert len(pngs) == 4
    rows = (sub / "frames.csv").read_text().splitlines()
    assert len(rows) == 1 + len(curb_eval.frames)
    js = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert js["datasets"][0]["summary"]["frames"] == 90
    table = summary_table([curb_eval])
    assert curb_eval.name in table and "precision" in table
    keys = {k for _, k, _, _, _ in target_verdicts([curb_eval])}
    assert "safe_precision" in keys and "latency_total_p99_ms" in keys


def test_summary_skips_warmup_and_handles_empty_metrics() -> None:
    def rec(i: int, **kw: float) -> FrameRecord:
        return FrameRecord(index=i, stamp_s=i * 0.03, n_footholds=1, n_points_in=10,
                           n_points_kept=5, latency_s={"total": 0.01 * (i + 1)},
                           drift_offset_m=0.0, drift_sigma_m=0.0, true_odom_z_m=0.0, **kw)

    rs = [rec(0, scored=True, foothold_area_m2=1.0, safe_area_m2=0.0)]
    rs += [rec(i, scored=True, foothold_area_m2=1.0, safe_area_m2=1.0) for i in range(1, 5)]
    s = summarize(rs, warmup_frames=1)
    assert s["safe_precision"] == 1.0 and s["frames_summarised"] == 4
    assert math.isnan(s["height_rmse_m"]) and math.isnan(s["coverage_recall"])
    assert s["latency_total_median_ms"] == pytest.approx(35.0)
    assert summarize(rs, warmup_frames=0)["safe_precision"] == pytest.approx(0.8)
