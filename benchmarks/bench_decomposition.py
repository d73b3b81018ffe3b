"""``footholds bench decomposition``: segmentation + convex decomposition per frame.

Cases are 160 x 160 maps at 0.04 m: synthetic stairs, synthetic stepping
stones (gaps unobserved) and crops of terrain.png from ``../shared/data``
(skipped when absent). For each frame it times the whole stage
(:func:`segment_terrain`: filters, classification, polygons, ACD,
whittling, messages) and reports footholds per frame and the covered area.

Anchors, in the same run and on the same region polygons:

* ``exact``: an exact convex partition (constrained Delaunay triangulation
  merged Hertel-Mehlhorn style, :func:`exact_convex_partition`); it covers
  its input exactly, so the comparison is pieces per frame at a coverage.
* ``coacd``: CoACD on the polygons extruded to prisms (a few polygons only:
  it takes hundreds of ms each), time and coverage of its pieces after
  whittling, against the project's ACD on the same polygons.

Coverage is reported twice: of the decomposition's input (the safe polygons
after the 5 cm margin, which is what an exact partition would cover) and of
the safe cells themselves (which the margin necessarily eats into); per frame
(statistics) and as case totals (covered area over input area, all frames).
The piece ratio is given per frame (median), per case (total pieces) and
over all frames.

Also measured: how often Algorithm 1's raw output leaves its input (random
star polygons and the ACD pieces of the frames), and how far.
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import time

import numpy as np
import shapely
from shapely.geometry import Polygon

from mapping_service.decomposition import (
    DecompositionConfig,
    decompose_polygon,
    exact_convex_partition,
)
from mapping_service.elevation_image import HeightGrid, load_height_grid
from mapping_service.terrain_segmentation import TerrainSegmentationConfig, segment_terrain
from mapping_service.whittling import whittle

from .common import BenchReport

NAME = "decomposition"
HELP = "segmentation + convex decomposition time, footholds and coverage vs an exact partition"

log = logging.getLogger(__name__)

RES = 0.04
N = 160


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=12, help="maps per case")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per map")
    parser.add_argument("--coacd-polygons", type=int, default=6,
                        help="polygons decomposed with CoACD (0 = skip)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", default=None,
                        help="validation data folder (default ../shared/data beside the repo)")


def _stairs(rng: np.random.Generator) -> np.ndarray:
    h = np.zeros((N, N))
    tread = int(rng.integers(7, 11))  # 0.28-0.40 m
    rise = rng.uniform(0.1, 0.18)
    start = int(rng.integers(10, 40))
    for k, r in enumerate(range(start, N, tread)):
        h[r:, :] = (k + 1) * rise
    # A wall on one side and a landing block.
    h[:, : int(rng.integers(5, 20))] = 2.0
    h += rng.normal(scale=0.003, size=h.shape)
    return h


def _stones(rng: np.random.Generator) -> np.ndarray:
    h = np.full((N, N), np.nan)
    n_st = int(rng.integers(8, 16))
    h[:20, :] = 0.0  # start platform
    for _ in range(n_st):
        i, j = rng.integers(20, N - 15, 2)
        a, b = rng.integers(9, 16, 2)  # 0.36-0.64 m stones
        h[i:i + a, j:j + b] = rng.uniform(-0.1, 0.25)
    return h + rng.normal(scale=0.003, size=h.shape)


def _terrain_crops(data: pathlib.Path | None, rng: np.random.Generator, n: int) -> list:
    if data is None:
        return []
    f = data / "elevation_images" / "terrain.png"
    if not f.is_file():
        return []
    g = load_height_grid(f, RES, 1.25)
    out = []
    for _ in range(n):
        i, j = rng.integers(0, g.heights.shape[0] - N, 2)
        out.append(g.heights[i:i + N, j:j + N].copy())
    return out


def _data_dir(arg: str | None) -> pathlib.Path | None:
    if arg:
        return pathlib.Path(arg)
    d = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return d if d.is_dir() else None


def _coverage(polys: list[np.ndarray], target: shapely.Geometry) -> float:
    if target.area <= 0:
        return 1.0
    if not polys:
        return 0.0
    u = shapely.union_all([Polygon(v) for v in polys])
    return float(u.intersection(target).area / target.area)


def _safe_geometry(safe: np.ndarray, grid: HeightGrid) -> shapely.Geometry:
    x, y = grid.geometry.cell_centers()
    r = 0.5 * RES
    boxes = shapely.box(x[safe] - r, y[safe] - r, x[safe] + r, y[safe] + r)
    return shapely.coverage_union_all(boxes) if len(boxes) else Polygon()


def _whittle_study(report: BenchReport, rng: np.random.Generator,
                   pieces: list[Polygon]) -> None:
    stars = []
    for _ in range(400):
        n = int(rng.integers(5, 25))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        r = rng.uniform(0.3, 1.0, n)
        p = Polygon(np.c_[r * np.cos(ang), r * np.sin(ang)])
        if p.is_valid:
            stars.append(p)
    for label, polys in (("random_star", stars), ("acd_pieces", pieces)):
        if not polys:
            continue
        case = {"inputs": label, "n": len(polys)}
        for norm in ("linear", "unit"):
            fails, areas, dists, kept = 0, [], [], []
            for p in polys:
                w = whittle(p, normalisation=norm, measure=True)
                kept.append(w.area / p.area)
                if not w.contained:
                    fails += 1
                    raw_area = Polygon(w.raw_vertices).area
                    areas.append(w.outside_area_m2 / max(raw_area, 1e-12))
                    dists.append(w.outside_distance_m / np.sqrt(p.area))
            m = f"whittle_{norm}"
            report.add_value(case, m, "raw_not_contained_rate", "1", fails / len(polys))
            if fails:
                report.add_stats(case, m, "raw_outside_area_rel", "1", areas)
                report.add_stats(case, m, "raw_outside_dist_rel_sqrt_area", "1", dists)
            report.add_stats(case, m, "area_kept_rel", "1", kept)


def run(args: argparse.Namespace) -> BenchReport:
    rng = np.random.default_rng(args.seed)
    cfg = TerrainSegmentationConfig()
    report = BenchReport(NAME, params={
        "map_cells": [N, N], "resolution_m": RES, "frames": args.frames,
        "repeats": args.repeats, "concavity_tau_m": cfg.decomposition.concavity_tau_m,
        "min_piece_area_m2": cfg.decomposition.min_piece_area_m2,
        "margin_m": cfg.regions.margin_m, "seed": args.seed,
        "note": "shared 2-core machine: wall times depend on the load; cpu time is "
                "process CPU time",
    })
    cases = {
        "stairs": [_stairs(rng) for _ in range(args.frames)],
        "stones": [_stones(rng) for _ in range(args.frames)],
    }
    crops = _terrain_crops(_data_dir(args.data), rng, args.frames)
    if crops:
        cases["terrain_crops"] = crops
    tot_exact = tot_ours = 0
    all_pieces: list[Polygon] = []
    coacd_polys: list[Polygon] = []
    for name, maps in cases.items():
        times, n_fh, cov_in, cov_safe, n_exact, t_exact, ratio = [], [], [], [], [], [], []
        small_times, cpu_times, small_cpu = [], [], []
        # Areas summed over the case's frames: covered / input (margin polygons, safe cells).
        area_in = [0.0, 0.0]
        area_safe = [0.0, 0.0]
        case_exact = case_ours = 0
        for h in maps:
            grid = HeightGrid.from_array(h, RES)
            res = segment_terrain(grid, cfg)  # warm-up and the figures
            for _ in range(args.repeats):
                c0 = time.process_time()
                t0 = time.perf_counter()
                r2 = segment_terrain(grid, cfg)
                times.append((time.perf_counter() - t0) * 1e3)
                cpu_times.append((time.process_time() - c0) * 1e3)
                if len(r2.footholds) <= 20:
                    small_times.append(times[-1])
                    small_cpu.append(cpu_times[-1])
            polys = [v for conv in res.convex for v in conv]
            n_fh.append(len(polys))
            inputs = shapely.union_all([r.polygon for r in res.regions]) if res.regions \
                else Polygon()
            safe_geom = _safe_geometry(res.safe, grid)
            cov_in.append(_coverage(polys, inputs))
            cov_safe.append(_coverage(polys, safe_geom))
            area_in[0] += cov_in[-1] * inputs.area
            area_in[1] += inputs.area
            area_safe[0] += cov_safe[-1] * safe_geom.area
            area_safe[1] += safe_geom.area
            t0 = time.perf_counter()
            exact = [q for r in res.regions for q in exact_convex_partition(r.polygon)]
            t_exact.append((time.perf_counter() - t0) * 1e3)
            n_exact.append(len(exact))
            tot_exact += len(exact)
            tot_ours += len(polys)
            case_exact += len(exact)
            case_ours += len(polys)
            if polys:
                ratio.append(len(exact) / len(polys))
            for pcs in res.pieces:
                all_pieces.extend(pcs)
            coacd_polys.extend(r.polygon for r in res.regions if r.polygon.area > 0.5)
        case = {"map": name}
        report.add_stats(case, "footholds", "frame_time", "ms", times)
        report.add_stats(case, "footholds", "frame_cpu_time", "ms", cpu_times)
        if small_times:
            report.add_stats({**case, "footholds_max": 20}, "footholds", "frame_time", "ms",
                             small_times)
            report.add_stats({**case, "footholds_max": 20}, "footholds", "frame_cpu_time", "ms",
                             small_cpu)
        report.add_stats(case, "footholds", "footholds_per_frame", "1", n_fh)
        report.add_stats(case, "footholds", "coverage_of_margin_polygons", "1", cov_in)
        report.add_stats(case, "footholds", "coverage_of_safe_cells", "1", cov_safe)
        report.add_stats(case, "exact", "pieces_per_frame", "1", n_exact)
        report.add_stats(case, "exact", "partition_time", "ms", t_exact)
        report.add_value(case, "exact", "coverage_of_margin_polygons", "1", 1.0)
        if area_in[1] > 0:
            report.add_value(case, "footholds", "coverage_of_margin_polygons_total", "1",
                             area_in[0] / area_in[1])
        if area_safe[1] > 0:
            report.add_value(case, "footholds", "coverage_of_safe_cells_total", "1",
                             area_safe[0] / area_safe[1])
        if ratio:
            report.add_ratio(case, "exact/footholds pieces per frame (median)",
                             float(np.median(ratio)))
        if case_ours:
            report.add_ratio(case, "exact/footholds pieces, case total", case_exact / case_ours)
    if tot_ours:
        report.add_ratio({"map": "all"}, "exact/footholds pieces, all frames", tot_exact / tot_ours)
    report.params["load_average_1min"] = _load_average()
    if args.coacd_polygons > 0:
        # Polygons with holes first (where ACD has work to do), then the largest.
        coacd_polys.sort(key=lambda p: (len(p.interiors), p.area), reverse=True)
        _coacd_study(report, coacd_polys[: args.coacd_polygons])
    _whittle_study(report, rng, [p for p in all_pieces if p.area > 1e-3][:400])
    return report


def _load_average() -> float:
    """1-minute load average (the machine is shared: timings depend on it)."""
    try:
        return float(pathlib.Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return float("nan")


def _coacd_study(report: BenchReport, polys: list[Polygon]) -> None:
    """CoACD vs the project's ACD on the same polygons: time, pieces, concavity, coverage."""
    try:
        import coacd  # noqa: F401
    except ImportError:
        log.warning("coacd not installed: skipping its comparison")
        return
    from mapping_service.acd import approximate_convex_decomposition, ring_of, vertex_concavity
    from mapping_service.decomposition import coacd_pieces

    case = {"polygons": len(polys), "with_holes": sum(len(p.interiors) > 0 for p in polys)}
    tau = DecompositionConfig().concavity_tau_m
    for method in ("footholds", "coacd"):
        times, n_pieces, conc, cover = [], [], [], []
        for p in polys:
            t0 = time.perf_counter()
            if method == "coacd":
                pieces = coacd_pieces(p)
            else:
                pieces = approximate_convex_decomposition(p, tau)
            times.append((time.perf_counter() - t0) * 1e3)
            n_pieces.append(len(pieces))
            conc.append(max((float(vertex_concavity(ring_of(q)).max()) for q in pieces),
                            default=0.0))
            cfg = DecompositionConfig(acd_method="acd" if method == "footholds" else "coacd")
            cover.append(_coverage(decompose_polygon(p, cfg), p))
        report.add_stats(case, method, "acd_time_per_polygon", "ms", times)
        report.add_stats(case, method, "acd_pieces_per_polygon", "1", n_pieces)
        report.add_stats(case, method, "acd_max_piece_concavity", "m", conc)
        report.add_stats(case, method, "coverage_after_whittling", "1", cover)
