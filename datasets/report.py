"""The evaluation report: summary tables, latency and IoU over time, pictures of selected frames.

:func:`write_report` turns :class:`~datasets.evaluate.DatasetEvaluation` s into a folder::

    DIR/summary.md              the summary table (one row per recording) and the targets
    DIR/summary.json            the same numbers, plus each recording's pipeline config
    DIR/<name>/frames.csv       every frame's scores
    DIR/<name>/latency.png      per-stage latency over the frames
    DIR/<name>/iou.png          safe-mask and foothold-union IoU, precision and coverage over time
    DIR/<name>/frame_<k>.png    map heights, footholds on the map, true terrain with footholds

Matplotlib runs on the Agg backend (no display needed).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from datasets.evaluate import TARGETS, DatasetEvaluation, FramePicture

__all__ = ["SUMMARY_COLUMNS", "summary_table", "write_report", "target_verdicts"]

log = logging.getLogger(__name__)

#: (summary key, column header, format) of the printed table.
SUMMARY_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("frames", "frames", "{:d}"),
    ("height_rmse_m", "RMSE cm", "{:.2f}", ),
    ("height_rmse_strict_m", "RMSE no-margin cm", "{:.2f}"),
    ("height_rmse_near_edge_m", "edge-band cm", "{:.2f}"),
    ("height_rmse_interior_m", "interior cm", "{:.2f}"),
    ("height_within_2sigma", "in 2sig", "{:.3f}"),
    ("safe_precision", "precision", "{:.4f}"),
    ("worst_height_error_m", "worst cm", "{:.1f}"),
    ("coverage_recall", "coverage", "{:.3f}"),
    ("safe_mask_iou_mean", "mask IoU", "{:.3f}"),
    ("foothold_union_iou_mean", "union IoU", "{:.3f}"),
    ("jitter_median_m", "jitter cm", "{:.1f}"),
    ("footholds_per_frame_mean", "fh/frame", "{:.1f}"),
    ("latency_total_median_ms", "total ms", "{:.1f}"),
    ("latency_total_p99_ms", "p99 ms", "{:.1f}"),
    ("latency_segmentation_median_ms", "seg ms", "{:.1f}"),
    ("latency_map_update_median_ms", "map ms", "{:.1f}"),
)

_CM_KEYS = {"height_rmse_m", "height_rmse_strict_m", "height_rmse_near_edge_m",
            "height_rmse_interior_m",
            "worst_height_error_m", "jitter_median_m"}


def _fmt(key: str, fmt: str, value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if key in _CM_KEYS:
        value = 100.0 * value
    return fmt.format(value)


def summary_table(evals: Sequence[DatasetEvaluation], *, markdown: bool = False) -> str:
    """The summary as aligned text (or a Markdown table), one row per recording."""
    head = ["dataset"] + [h for _, h, _ in SUMMARY_COLUMNS]
    rows = [[e.name] + [_fmt(k, f, e.summary.get(k)) for k, _, f in SUMMARY_COLUMNS]
            for e in evals]
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    out = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                     enumerate(zip(r, widths, strict=True))) for r in [head, *rows]]
    return "\n".join(out)


def target_verdicts(evals: Sequence[DatasetEvaluation]) -> list[tuple[str, str, str, float, bool]]:
    """``(dataset, key, comparison, target, met)`` for every target of issue 7."""
    out = []
    for e in evals:
        for key, op, val in TARGETS:
            v = e.summary.get(key, math.nan)
            ok = bool(math.isfinite(v) and (v >= val if op == ">=" else v <= val))
            out.append((e.name, key, op, val, ok))
    return out


def _plot_over_time(ev: DatasetEvaluation, folder: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    idx = np.array([r.index for r in ev.frames])
    stages = sorted({k for r in ev.frames for k in r.latency_s})
    fig, ax = plt.subplots(figsize=(9, 4))
    for st in stages:
        ax.plot(idx, [1e3 * r.latency_s.get(st, math.nan) for r in ev.frames], label=st, lw=1)
    ax.axhline(16.0, color="k", ls="--", lw=0.8, label="16 ms target")
    ax.set_xlabel("frame")
    ax.set_ylabel("latency (ms)")
    ax.set_yscale("log")
    ax.set_title(f"{ev.name}: per-stage latency")
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(folder / "latency.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(idx, [r.safe_mask_iou for r in ev.frames], label="safe-mask IoU", lw=1)
    ax.plot(idx, [r.foothold_union_iou for r in ev.frames], label="foothold-union IoU", lw=1)
    ax.plot(idx, [r.precision for r in ev.frames], label="precision", lw=1)
    ax.plot(idx, [r.coverage_recall for r in ev.frames], label="coverage", lw=1)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("frame")
    ax.set_title(f"{ev.name}: consistency and quality over time")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(folder / "iou.png", dpi=100)
    plt.close(fig)


def _plot_frame(ev: DatasetEvaluation, pic: FramePicture, folder: pathlib.Path) -> pathlib.Path:
    import matplotlib.pyplot as plt

    g = pic.grid
    r = g.resolution_m
    x0, y0 = g.origin_xy_m
    ext = (y0, y0 + r * g.shape[1], x0, x0 + r * g.shape[0])  # imshow: columns = y, rows = x
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.8))
    h = np.asarray(pic.height_m, dtype=np.float64)
    vmin, vmax = (np.nanmin(h), np.nanmax(h)) if np.isfinite(h).any() else (0.0, 1.0)
    kw = {"origin": "lower", "extent": ext, "cmap": "viridis", "vmin": vmin, "vmax": vmax}
    im = axes[0].imshow(h, **kw)
    axes[0].set_title(f"map heights (odom), frame {pic.index}")
    fig.colorbar(im, ax=axes[0], fraction=0.046, label="m")
    axes[1].imshow(h, **kw)
    if pic.safe is not None:
        axes[1].imshow(np.where(pic.safe, 1.0, np.nan), origin="lower", extent=ext,
                       cmap="Greys", alpha=0.35, vmin=0, vmax=1)
    for f in pic.footholds:
        v = np.vstack([f.vertices[:, :2], f.vertices[:1, :2]])
        axes[1].plot(v[:, 1], v[:, 0], "r-", lw=1.2)
    axes[1].set_title(f"safe mask (grey) and {len(pic.footholds)} footholds (red)")
    T = pic.T_world_odom
    if ev.terrain_json is not None:
        from datasets.frames import GroundTruth

        terrain = GroundTruth(terrain_json=ev.terrain_json).terrain()
        X, Y = g.centres()
        xw = T[0, 0] * X + T[0, 1] * Y + T[0, 3]
        yw = T[1, 0] * X + T[1, 1] * Y + T[1, 3]
        true = terrain.height(np.stack([xw, yw], axis=-1)) - T[2, 3]  # world -> odom heights
        im2 = axes[2].imshow(true, **kw)
        fig.colorbar(im2, ax=axes[2], fraction=0.046, label="m")
        for f in pic.footholds:
            v = np.vstack([f.vertices[:, :2], f.vertices[:1, :2]])
            axes[2].plot(v[:, 1], v[:, 0], "r-", lw=1.2)
        axes[2].set_title("true terrain (in odom) and footholds")
    else:
        axes[2].set_title("no ground truth")
    for ax in axes:
        ax.plot(pic.base_xy_m[1], pic.base_xy_m[0], "w^", ms=8, mec="k")
        ax.set_xlabel("y (m)")
        ax.set_ylabel("x (m)")
        ax.invert_xaxis()  # y to the left, as seen from above facing +x
    fig.tight_layout()
    out = folder / f"frame_{pic.index:04d}.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _write_csv(ev: DatasetEvaluation, path: pathlib.Path) -> None:
    rows = [r.as_dict() for r in ev.frames]
    stages = sorted({k for r in rows for k in r["latency_ms"]})
    keys = [k for k in rows[0] if k not in ("latency_ms", "jitter_m")]
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(keys + [f"latency_{s}_ms" for s in stages] + ["jitter_max_m"])
        for r in rows:
            jit = max(r["jitter_m"]) if r["jitter_m"] else math.nan
            w.writerow([r[k] for k in keys] + [r["latency_ms"].get(s, math.nan) for s in stages]
                       + [jit])


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.generic):
        return _json_safe(v.item())
    return v


def summary_json(evals: Sequence[DatasetEvaluation], *, frames: bool = False) -> dict[str, Any]:
    """Summary (and optionally every frame) of each recording as plain JSON."""
    out: dict[str, Any] = {"targets": [{"key": k, "op": o, "value": v} for k, o, v in TARGETS],
                           "datasets": []}
    for e in evals:
        d: dict[str, Any] = {"name": e.name, "source": e.source, "summary": e.summary,
                             "targets_met": {k: ok for n, k, _, _, ok in target_verdicts([e])},
                             "pipeline_config": e.pipeline_config}
        if frames:
            d["frames"] = [r.as_dict() for r in e.frames]
        out["datasets"].append(d)
    return _json_safe(out)


def write_report(evals: Sequence[DatasetEvaluation], folder: str | pathlib.Path,
                 *, pictures: bool = True) -> pathlib.Path:
    """Write the report folder (see the module docstring); returns the summary.md path."""
    import matplotlib

    matplotlib.use("Agg")
    root = pathlib.Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    lines = ["# Foothold evaluation", "", summary_table(evals, markdown=True), "",
             "Targets (issue 7):", ""]
    for name, key, op, val, ok in target_verdicts(evals):
        v = next(e.summary.get(key) for e in evals if e.name == name)
        shown = f"{v:.4g}" if isinstance(v, float) and math.isfinite(v) else "-"
        lines.append(f"- {name}: {key} = {shown} (target {op} {val}): "
                     f"{'met' if ok else 'NOT met'}")
    lines += ["", "Where the uncovered steppable area was lost (share of the target area):", ""]
    for e in evals:
        sm = e.summary
        lines.append(f"- {e.name}: not safe {_fmt('', '{:.3f}', sm.get('coverage_lost_unsafe'))}, "
                     f"safe but outside the polygons (margin, dropped regions) "
                     f"{_fmt('', '{:.3f}', sm.get('coverage_lost_outside_polygons'))}, in a "
                     f"polygon but in no foothold (decomposition) "
                     f"{_fmt('', '{:.3f}', sm.get('coverage_lost_in_polygons'))}")
    lines += ["", "Heights and jitter in the table are in cm; latency in ms (median unless p99).",
              "Per recording: frames.csv, latency.png, iou.png and frame_*.png pictures.", ""]
    for e in evals:
        sub = root / e.name
        sub.mkdir(parents=True, exist_ok=True)
        _write_csv(e, sub / "frames.csv")
        if pictures:
            _plot_over_time(e, sub)
            for pic in e.pictures:
                p = _plot_frame(e, pic, sub)
                lines.append(f"![{e.name} frame {pic.index}]({e.name}/{p.name})")
    md = root / "summary.md"
    md.write_text("\n".join(lines) + "\n", encoding="utf-8")
    (root / "summary.json").write_text(json.dumps(summary_json(evals), indent=1) + "\n",
                                       encoding="utf-8")
    log.info("report written to %s", root)
    return md
