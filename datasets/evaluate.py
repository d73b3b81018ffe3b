"""Run the mapping pipeline over a recording and score every frame against its ground truth.

:func:`evaluate_frames` drives a :class:`mapping_service.pipeline.MappingPipeline`
over :class:`~datasets.frames.DatasetFrame` s as fast as it can and applies
:mod:`datasets.metrics` to each frame that carries ground truth (a true
sensor pose and the terrain); :func:`evaluate_dataset` opens a path or a
built-in name first. :func:`summarize` pools the frames into one row: error
sums over cells, areas over frames, means of the frame-to-frame IoUs,
percentiles of latency and jitter. ``footholds eval`` (``datasets.cli_eval``... in
:mod:`mapping_service.cli_eval`) and ``make demo`` print that row;
:mod:`datasets.report` draws the rest.

The first ``warmup_frames`` frames are scored but left out of the summary:
the map starts empty and the first footholds appear once the camera has seen
the ground in front (0.3 s at 30 Hz by default).

Examples
--------
>>> from datasets.builtin import open_builtin                       # doctest: +SKIP
>>> ev = evaluate_frames(open_builtin("curb"), name="curb")          # doctest: +SKIP
>>> ev.summary["safe_precision"] >= 0.98                             # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
import pathlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from datasets.errors import DatasetError
from datasets.frames import DatasetFrame
from datasets.metrics import (
    GridFrame,
    boundary_jitter,
    coverage_metrics,
    elevation_metrics,
    foothold_union_iou,
    latency_stats,
    mask_iou,
    safety_metrics,
    world_from_odom,
)
from foothold_api.messages import ConvexFoothold

if TYPE_CHECKING:
    from mapping_service.pipeline import PipelineConfig

__all__ = [
    "FrameRecord",
    "FramePicture",
    "DatasetEvaluation",
    "evaluate_frames",
    "evaluate_dataset",
    "summarize",
    "resolve_dataset",
    "TARGETS",
]

log = logging.getLogger(__name__)

#: Issue 7's targets on the built-in recordings: (summary key, comparison, value).
TARGETS: tuple[tuple[str, str, float], ...] = (
    ("safe_precision", ">=", 0.98),
    ("coverage_recall", ">=", 0.75),
    ("height_rmse_m", "<=", 0.015),
    ("safe_mask_iou_mean", ">=", 0.95),
    ("latency_total_median_ms", "<=", 16.0),
    ("latency_total_p99_ms", "<=", 33.0),
)


@dataclass
class FrameRecord:
    """Scores of one frame (NaN where a metric does not apply; see :mod:`datasets.metrics`)."""

    index: int
    stamp_s: float
    n_footholds: int
    n_points_in: int
    n_points_kept: int
    latency_s: dict[str, float]
    drift_offset_m: float
    drift_sigma_m: float
    true_odom_z_m: float  # z of the world origin in odom: the odom drift since the start
    scored: bool = False
    height_sq_sum: float = 0.0
    height_abs_sum: float = 0.0
    height_n: int = 0
    height_edge_sq_sum: float = 0.0  # the edge band's share of height_sq_sum / height_n
    height_edge_n: int = 0
    height_strict_sq_sum: float = 0.0  # no edge margin (metrics.EDGE_MARGIN_M = 0)
    height_strict_n: int = 0
    height_within_2sigma_n: int = 0
    height_rmse_m: float = math.nan
    observed_share: float = math.nan
    foothold_area_m2: float = 0.0
    safe_area_m2: float = 0.0
    void_area_m2: float = 0.0
    precision: float = math.nan
    worst_height_error_m: float = math.nan
    max_normal_error_deg: float = math.nan
    area_outside_polygons_m2: float = math.nan
    coverage_target: int = 0
    coverage_covered: int = 0
    coverage_recall: float = math.nan
    coverage_missed_unsafe: int = 0
    coverage_missed_outside_polygons: int = 0
    coverage_missed_in_polygons: int = 0
    safe_mask_iou: float = math.nan
    foothold_union_iou: float = math.nan
    jitter_m: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON fields (floats, ints, lists)."""
        out = dict(self.__dict__)
        out["latency_ms"] = {k: 1e3 * v for k, v in self.latency_s.items()}
        del out["latency_s"]
        return out


@dataclass(frozen=True, eq=False)
class FramePicture:
    """What the report draws for one selected frame (odom map, world terrain).

    Attributes
    ----------
    index : int
    height_m : (n_x, n_y) array
        Map heights in odom, NaN where invalid.
    safe : (n_x, n_y) bool array or None
    grid : GridFrame
    footholds : tuple of ConvexFoothold
        In odom.
    T_world_odom : (4, 4) array
    base_xy_m : (2,) array
        Robot base in odom.
    """

    index: int
    height_m: np.ndarray
    safe: np.ndarray | None
    grid: GridFrame
    footholds: tuple[ConvexFoothold, ...]
    T_world_odom: np.ndarray
    base_xy_m: np.ndarray


@dataclass(eq=False)
class DatasetEvaluation:
    """Everything ``footholds eval`` learnt about one recording."""

    name: str
    source: str
    frames: list[FrameRecord]
    summary: dict[str, Any]
    pictures: list[FramePicture]
    terrain_json: str | None
    pipeline_config: dict[str, Any]


def resolve_dataset(spec: str, cache: str | pathlib.Path | None = None) -> tuple[str, Any]:
    """``(name, reader)`` for a path or ``builtin:NAME`` (the recording is generated once).

    Raises
    ------
    DatasetError
        Unknown built-in name or a path no reader understands.
    """
    from datasets.builtin import BUILTIN, open_builtin
    from datasets.readers import open_dataset

    if spec.startswith("builtin:"):
        name = spec.split(":", 1)[1]
        return name, open_builtin(name, cache=cache)
    p = pathlib.Path(spec)
    if not p.exists() and spec in BUILTIN:
        return spec, open_builtin(spec, cache=cache)
    return p.name.split("-seed")[0] or spec, open_dataset(p)


def _expected_frames(reader: Any) -> int | None:
    """Frames of a footholds recording from its description (as ``record_simulation`` writes)."""
    info: Any = getattr(reader, "info", None)
    if not isinstance(info, dict):
        return None
    try:
        rec = info["recording"]
        dt = float(info["walk"]["time_step_s"])
        n_samples = int(math.floor(rec["seconds"] / dt + 1e-9))
        every = max(1, int(round(rec["camera_period_s"] / dt)))
        return -(-n_samples // every)
    except (TypeError, KeyError, ZeroDivisionError, ValueError):
        return None


def evaluate_frames(
    frames: Iterable[DatasetFrame],
    *,
    name: str = "dataset",
    config: PipelineConfig | None = None,
    picture_fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0),
    expected_frames: int | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    warmup_frames: int = 10,
    max_frames: int | None = None,
    timer: Callable[[], float] | None = None,
) -> DatasetEvaluation:
    """Run the pipeline over ``frames`` and score each one.

    Parameters
    ----------
    frames : iterable of DatasetFrame
        A reader; frames without a true sensor pose or terrain are run but not scored.
    name : str
        Label for tables and file names.
    config : PipelineConfig, optional
    picture_fractions : tuple of float
        Frames kept for pictures, as fractions of ``expected_frames`` (or of
        the frames read, when unknown: then the last frame only).
    expected_frames : int, optional
        Frame count for progress and picture selection.
    progress : callable(done, total), optional
    warmup_frames : int
        Frames left out of the summary at the start.
    max_frames : int, optional
        Stop after this many frames.
    timer : callable () -> float, optional
        Latency clock of the pipeline (``time.perf_counter`` by default).
    """
    from mapping_service.pipeline import MappingPipeline, PipelineConfig

    cfg = config if config is not None else PipelineConfig()
    pipe = MappingPipeline(cfg) if timer is None else MappingPipeline(cfg, timer=timer)
    n_exp = expected_frames if max_frames is None else min(expected_frames or max_frames,
                                                           max_frames)
    want = sorted({max(0, min(int(round(f * n_exp)) - 1, n_exp - 1)) for f in picture_fractions}
                  ) if n_exp else []
    records: list[FrameRecord] = []
    pictures: list[FramePicture] = []
    prev: tuple[np.ndarray | None, GridFrame, tuple[ConvexFoothold, ...]] | None = None
    terrain_json: str | None = None
    last_pic: FramePicture | None = None
    source = ""
    for k, fr in enumerate(frames):
        if max_frames is not None and k >= max_frames:
            break
        source = source or fr.source
        out = pipe.process(fr.cloud, fr.state, fr.stamp_ns * 1e-9)
        snap = out.snapshot
        grid = GridFrame(snap.shape, snap.resolution_m, snap.origin_xy_m)
        safe = out.segmentation.safe if out.segmentation is not None else None
        truth = fr.truth
        T = None
        if truth is not None and truth.sensor_pose is not None:
            T = world_from_odom(truth.sensor_pose, fr.cloud.sensor_pose)
        rec = FrameRecord(
            index=fr.index, stamp_s=fr.stamp_ns * 1e-9, n_footholds=len(out.footholds),
            n_points_in=out.n_points_in, n_points_kept=out.n_points_kept,
            latency_s=dict(out.latency_s), drift_offset_m=out.drift.offset_m,
            drift_sigma_m=out.drift.sigma_m,
            true_odom_z_m=math.nan if T is None else float(-T[2, 3]))
        if T is not None and truth is not None and truth.terrain_json is not None:
            terrain_json = truth.terrain_json
            _score(rec, out, grid, truth.terrain(), T)
        if prev is not None:
            p_safe, p_grid, p_fl = prev
            if safe is not None and p_safe is not None:
                rec.safe_mask_iou = mask_iou(p_safe, p_grid, safe, grid)
            if out.footholds or p_fl:
                rec.foothold_union_iou = foothold_union_iou(p_fl, out.footholds, p_grid, grid)
            rec.jitter_m = boundary_jitter(p_fl, out.footholds).tolist()
        prev = (safe, grid, out.footholds)
        records.append(rec)
        pic_needed = k in want
        if pic_needed or not want:
            pic = FramePicture(
                index=fr.index, height_m=np.array(snap.height_m), safe=safe, grid=grid,
                footholds=out.footholds, T_world_odom=np.eye(4) if T is None else T,
                base_xy_m=np.array((fr.state.base_pose[:2, 3] if fr.state is not None
                                    else fr.cloud.sensor_pose[:2, 3]), dtype=np.float64))
            if pic_needed:
                pictures.append(pic)
            last_pic = pic
        if progress is not None:
            progress(k + 1, n_exp)
    if not records:
        raise DatasetError(f"{name}: the recording holds no frame")
    if not pictures and last_pic is not None:
        pictures.append(last_pic)
    from foothold_api.config import to_dict

    return DatasetEvaluation(name=name, source=source, frames=records,
                             summary=summarize(records, warmup_frames=warmup_frames),
                             pictures=pictures, terrain_json=terrain_json,
                             pipeline_config=to_dict(cfg))


def _score(rec: FrameRecord, out: Any, grid: GridFrame, terrain: Any, T: np.ndarray) -> None:
    snap = out.snapshot
    rec.scored = True
    em = elevation_metrics(snap.height_m, snap.variance_m2, snap.valid, grid, terrain, T)
    rec.height_n = em.n_scored
    rec.height_sq_sum = float(np.sum(em.errors_m**2))
    rec.height_abs_sum = float(np.sum(np.abs(em.errors_m)))
    rec.height_within_2sigma_n = int(np.sum(np.abs(em.errors_m) <= 2.0 * em.sigmas_m))
    rec.height_strict_n = em.n_scored_strict
    rec.height_strict_sq_sum = em.sq_sum_strict_m2
    rec.height_edge_n = int(em.near_edge.sum())
    rec.height_edge_sq_sum = float(np.sum(em.errors_m[em.near_edge] ** 2))
    rec.height_rmse_m = em.rmse_m
    rec.observed_share = em.observed_share
    polys = ([r.polygon for r in out.segmentation.regions] if out.segmentation is not None
             else [])
    sm = safety_metrics(out.footholds, terrain, T, polygons=polys)
    rec.foothold_area_m2 = sm.total_area_m2
    rec.safe_area_m2 = sm.safe_area_m2
    rec.void_area_m2 = sm.void_area_m2
    rec.precision = sm.precision
    rec.worst_height_error_m = sm.worst_height_error_m
    ne = sm.normal_errors_deg[np.isfinite(sm.normal_errors_deg)]
    rec.max_normal_error_deg = float(ne.max()) if ne.size else math.nan
    rec.area_outside_polygons_m2 = sm.area_outside_polygons_m2
    safe = out.segmentation.safe if out.segmentation is not None else np.zeros(grid.shape, bool)
    cm = coverage_metrics(out.footholds, snap.valid, grid, terrain, T, safe=safe, polygons=polys)
    rec.coverage_target = cm.n_target
    rec.coverage_covered = cm.n_covered
    rec.coverage_recall = cm.recall
    rec.coverage_missed_unsafe = cm.n_missed_unsafe
    rec.coverage_missed_outside_polygons = cm.n_missed_outside_polygons
    rec.coverage_missed_in_polygons = cm.n_missed_in_polygons


def _nanstat(values: list[float], fn: Callable[[np.ndarray], Any]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(fn(v)) if v.size else math.nan


def summarize(records: list[FrameRecord], *, warmup_frames: int = 10) -> dict[str, Any]:
    """Pool per-frame records into one summary row (see the module docstring).

    Keys: ``frames``, ``frames_scored``, ``height_rmse_m``, ``height_mae_m``,
    ``height_rmse_near_edge_m`` / ``_interior_m`` and ``height_near_edge_share`` /
    ``_sq_share`` (the scored cells split at one cell from an edge),
    ``height_rmse_strict_m`` and ``height_scored_share_of_strict`` (no edge margin),
    ``height_within_2sigma``, ``observed_share``, ``safe_precision``,
    ``worst_height_error_m`` (max over frames), ``max_normal_error_deg``,
    ``area_outside_polygons_share``, ``void_area_share``, ``coverage_recall`` and where the
    rest was lost (``coverage_lost_unsafe`` / ``_outside_polygons`` / ``_in_polygons``),
    ``safe_mask_iou_mean`` / ``_min``, ``foothold_union_iou_mean`` / ``_min``,
    ``jitter_median_m`` / ``_p99_m`` / ``_max_m``, ``footholds_per_frame_mean`` /
    ``_min`` / ``_max``, ``drift_final_error_m`` and ``latency_<stage>_<stat>_ms``.
    """
    rs = records[warmup_frames:] if len(records) > warmup_frames else records[-1:]
    sc = [r for r in rs if r.scored]
    n_h = sum(r.height_n for r in sc)
    n_e = sum(r.height_edge_n for r in sc)
    n_s = sum(r.height_strict_n for r in sc)
    area = sum(r.foothold_area_m2 for r in sc)
    tgt = sum(r.coverage_target for r in sc)
    jit = [j for r in rs for j in r.jitter_m]
    out: dict[str, Any] = {
        "frames": len(records),
        "frames_summarised": len(rs),
        "frames_scored": len(sc),
        "height_rmse_m": math.sqrt(sum(r.height_sq_sum for r in sc) / n_h) if n_h else math.nan,
        "height_mae_m": sum(r.height_abs_sum for r in sc) / n_h if n_h else math.nan,
        # Without the 5 mm edge margin (the definition before 12:45 UTC, 2026-12-12).
        "height_rmse_strict_m": (math.sqrt(sum(r.height_strict_sq_sum for r in sc) / n_s)
                                 if n_s else math.nan),
        "height_scored_share_of_strict": n_h / n_s if n_s else math.nan,
        # The same cells split into the edge band (within one cell of an edge) and the rest.
        "height_rmse_near_edge_m": (math.sqrt(sum(r.height_edge_sq_sum for r in sc) / n_e)
                                    if n_e else math.nan),
        "height_rmse_interior_m": (math.sqrt(sum(r.height_sq_sum - r.height_edge_sq_sum
                                                 for r in sc) / (n_h - n_e))
                                   if n_h > n_e else math.nan),
        "height_near_edge_share": n_e / n_h if n_h else math.nan,
        "height_near_edge_sq_share": (sum(r.height_edge_sq_sum for r in sc)
                                      / max(sum(r.height_sq_sum for r in sc), 1e-300)
                                      if n_h else math.nan),
        "height_within_2sigma": (sum(r.height_within_2sigma_n for r in sc) / n_h if n_h
                                 else math.nan),
        "observed_share": _nanstat([r.observed_share for r in sc], np.mean),
        "safe_precision": sum(r.safe_area_m2 for r in sc) / area if area > 0 else math.nan,
        "worst_height_error_m": _nanstat([r.worst_height_error_m for r in sc], np.max),
        "worst_height_error_median_m": _nanstat([r.worst_height_error_m for r in sc], np.median),
        "max_normal_error_deg": _nanstat([r.max_normal_error_deg for r in sc], np.max),
        "area_outside_polygons_share": (_nanstat([r.area_outside_polygons_m2 for r in sc], np.sum)
                                        / area if area > 0 else math.nan),
        "void_area_share": sum(r.void_area_m2 for r in sc) / area if area > 0 else math.nan,
        "coverage_recall": (sum(r.coverage_covered for r in sc) / tgt if tgt else math.nan),
        # Where the uncovered share went (the three sum to 1 - coverage_recall).
        "coverage_lost_unsafe": (sum(r.coverage_missed_unsafe for r in sc) / tgt if tgt
                                 else math.nan),
        "coverage_lost_outside_polygons": (sum(r.coverage_missed_outside_polygons for r in sc)
                                           / tgt if tgt else math.nan),
        "coverage_lost_in_polygons": (sum(r.coverage_missed_in_polygons for r in sc) / tgt
                                      if tgt else math.nan),
        "safe_mask_iou_mean": _nanstat([r.safe_mask_iou for r in rs], np.mean),
        "safe_mask_iou_min": _nanstat([r.safe_mask_iou for r in rs], np.min),
        "foothold_union_iou_mean": _nanstat([r.foothold_union_iou for r in rs], np.mean),
        "foothold_union_iou_min": _nanstat([r.foothold_union_iou for r in rs], np.min),
        "jitter_median_m": _nanstat(jit, np.median),
        "jitter_p99_m": _nanstat(jit, lambda v: np.percentile(v, 99)),
        "jitter_max_m": _nanstat(jit, np.max),
        "footholds_per_frame_mean": float(np.mean([r.n_footholds for r in rs])),
        "footholds_per_frame_min": int(min(r.n_footholds for r in rs)),
        "footholds_per_frame_max": int(max(r.n_footholds for r in rs)),
    }
    last = records[-1]
    out["drift_final_error_m"] = (last.drift_offset_m - last.true_odom_z_m
                                  if math.isfinite(last.true_odom_z_m) else math.nan)
    stages = sorted({k for r in rs for k in r.latency_s})
    for st in stages:
        stats = latency_stats([r.latency_s[st] for r in rs if st in r.latency_s])
        for key, v in stats.items():
            out[f"latency_{st}_{key}"] = v
    return out


def evaluate_dataset(spec: str, *, config: PipelineConfig | None = None,
                     cache: str | pathlib.Path | None = None, **kwargs: Any) -> DatasetEvaluation:
    """:func:`evaluate_frames` on a path or built-in name (see :func:`resolve_dataset`)."""
    name, reader = resolve_dataset(spec, cache)
    kwargs.setdefault("expected_frames", _expected_frames(reader))
    if kwargs["expected_frames"] is None:
        # Readers learn the recording info on their first pass; ask for it through one.
        it = iter(reader)
        first = next(it, None)
        kwargs["expected_frames"] = _expected_frames(reader)
        frames: Iterable[DatasetFrame] = ([] if first is None else _chain(first, it))
    else:
        frames = reader
    return evaluate_frames(frames, name=name, config=config, **kwargs)


def _chain(first: DatasetFrame, rest: Iterable[DatasetFrame]) -> Iterable[DatasetFrame]:
    yield first
    yield from rest
