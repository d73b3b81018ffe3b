"""``footholds segment FILE --resolution-m R --height-scale-m S [--json OUT] [--plot OUT.png]``.

Segments a saved elevation image (PNG, grey = height) or ``.npy`` height
grid into convex footholds and writes them as JSON (and optionally a plot),
so any saved map can be decomposed offline.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from typing import Any

import numpy as np

from foothold_api.config import from_mapping, load_file
from mapping_service.elevation_image import load_height_grid
from mapping_service.terrain_segmentation import (
    SegmentationResult,
    TerrainSegmentationConfig,
    segment_terrain,
)

__all__ = ["register", "CONFIG_SECTIONS", "result_to_json", "plot_result"]

#: Configuration section of the segmentation stage.
CONFIG_SECTIONS = {"segmentation": TerrainSegmentationConfig}


def result_to_json(res: SegmentationResult, runtime_ms: float | None = None) -> dict[str, Any]:
    """Plain-JSON summary of a segmentation: footholds and intermediate counts."""
    fh = []
    for f in res.footholds:
        fh.append({
            "id": f.foothold_id,
            "normal": f.normal.tolist(),
            "offset_m": f.offset,
            "area_m2": f.area_m2,
            "A": f.A.tolist(),
            "c": f.c.tolist(),
            "vertices": f.vertices.tolist(),
        })
    out: dict[str, Any] = {
        "frame_id": "odom",
        "n_footholds": len(fh),
        "safe_cells": int(res.safe.sum()),
        "regions": [
            {"label": r.label, "area_m2": r.polygon.area, "holes": len(r.polygon.interiors),
             "normal": r.normal.tolist(), "offset_m": r.offset, "rms_m": r.rms_m}
            for r in res.regions
        ],
        "acd_pieces": sum(len(p) for p in res.pieces),
        "raw_whittle_not_contained": res.raw_not_contained,
        "footholds": fh,
    }
    if runtime_ms is not None:
        out["runtime_ms"] = runtime_ms
    return out


def plot_result(res: SegmentationResult, heights: np.ndarray, extent: tuple[float, ...],
                path: str) -> None:
    """Save a figure: heights with the safe mask, region polygons and footholds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    # Shown like the image (grid_map convention): y grows to the left, x upwards.
    x0, x1, y0, y1 = extent
    ext = (y1, y0, x0, x1)
    for ax, title in zip(axes, ("heights and safe mask", "regions and footholds"), strict=True):
        ax.set_title(title)
        ax.set_xlabel("y [m]")
        ax.set_ylabel("x [m]")
    im = axes[0].imshow(heights, extent=ext, origin="upper", cmap="viridis")
    fig.colorbar(im, ax=axes[0], shrink=0.7, label="height [m]")
    axes[0].imshow(np.ma.masked_where(res.safe, np.ones_like(heights)), extent=ext,
                   origin="upper", cmap="gray", alpha=0.5, vmin=0, vmax=2)
    axes[1].imshow(res.safe, extent=ext, origin="upper", cmap="gray", alpha=0.3)
    for r in res.regions:
        ring = np.asarray(r.polygon.exterior.coords)
        axes[1].plot(ring[:, 1], ring[:, 0], "b-", lw=0.8)
        for h in r.polygon.interiors:
            hr = np.asarray(h.coords)
            axes[1].plot(hr[:, 1], hr[:, 0], "b--", lw=0.8)
    for f in res.footholds:
        v = np.vstack([f.vertices, f.vertices[:1]])
        axes[1].fill(v[:, 1], v[:, 0], alpha=0.35)
        axes[1].plot(v[:, 1], v[:, 0], "r-", lw=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _cmd_segment(args: argparse.Namespace) -> int:
    cfg = TerrainSegmentationConfig()
    if args.config:
        data = load_file(args.config)
        section = data.get("segmentation", data)
        cfg = from_mapping(TerrainSegmentationConfig, section)
    grid = load_height_grid(args.file, args.resolution_m, args.height_scale_m,
                            alpha_invalid=args.alpha_invalid)
    t0 = time.perf_counter()
    res = segment_terrain(grid, cfg)
    runtime_ms = (time.perf_counter() - t0) * 1e3
    summary = result_to_json(res, runtime_ms)
    print(f"{args.file}: {grid.heights.shape[0]}x{grid.heights.shape[1]} cells at "
          f"{grid.geometry.resolution_m} m: {len(res.regions)} regions, "
          f"{summary['acd_pieces']} ACD pieces, {len(res.footholds)} footholds "
          f"in {runtime_ms:.1f} ms")
    if args.json:
        p = pathlib.Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(summary, indent=1) + "\n")
        print(f"wrote {p}")
    if args.plot:
        xs, ys = grid.geometry.cell_centers()
        r = 0.5 * grid.geometry.resolution_m
        extent = (float(xs.min()) - r, float(xs.max()) + r, float(ys.min()) - r,
                  float(ys.max()) + r)
        plot_result(res, grid.heights, extent, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def register(sub: Any) -> None:
    """Add ``footholds segment``."""
    p = sub.add_parser("segment", help="segment an elevation image or .npy grid into footholds")
    p.add_argument("file", help="PNG (grey = height) or .npy (metres) height grid")
    p.add_argument("--resolution-m", type=_positive, required=True, help="cell size [m]")
    p.add_argument("--height-scale-m", type=_positive, default=1.0,
                   help="height of full grey [m] (multiplier for .npy)")
    p.add_argument("--json", metavar="OUT", help="write footholds as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="write a figure")
    p.add_argument("--config", help="YAML/TOML with a 'segmentation' section")
    p.add_argument("--alpha-invalid", action="store_true",
                   help="treat image pixels with alpha < 128 as unobserved")
    p.set_defaults(func=_cmd_segment)

