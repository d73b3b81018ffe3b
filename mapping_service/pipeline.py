"""The whole perception pipeline as one object: depth frame -> drift-corrected footholds.

``crop -> drift correction -> ElevationMap.update -> segmentation and
decomposition -> ConvexFoothold list`` (ARCHITECTURE.md, data flow), with the
time each stage took. The same :class:`MappingPipeline` runs live inside the
service (:mod:`mapping_service.pipeline_source`), on a recorded dataset as fast
as it can (``footholds eval``, ``footholds bench mapping``) and in tests.

Order of one :meth:`MappingPipeline.process` call, as in the paper (Acosta &
Posa 2023, "Drift Correction using the Stance Foot": the map is shifted
"before each point cloud update"):

1. **drift**: the stance foot of the newest ``RobotState`` and the map cells
   under it (:func:`mapping_service.drift.foot_patch_from_map`) update the
   drift corrector; the map is shifted in place by the change of the offset
   (``ElevationMap.shift_heights``), so it stays in the estimator's ``odom``;
2. **map_update**: the frame is cropped (near band, depth band, foot boxes:
   :mod:`mapping_service.preprocess`, run inside the map update) and fused;
3. **snapshot**: the grid is copied out as a :class:`HeightGrid`;
4. **segmentation**: :class:`mapping_service.terrain_segmentation.TerrainSegmenter`
   (filters, steppability, polygons with the margin, ACD, whittling, planes,
   persistent ids).

Footholds are in ``odom`` and corrected for drift (the published frame of
ARCHITECTURE.md). Time is an argument: ``t_s`` is the frame's stamp; only the
latency measurement reads a clock, the injected ``timer``.

Sign convention of the drift offset (``docs/drift.md``): ``offset_m = z_odom -
z_map``; upward odom drift gives a positive offset.

Examples
--------
>>> import numpy as np
>>> from foothold_api.messages import Header, PointCloudFrame, RobotState
>>> from mapping_service.preprocess import PreprocessConfig
>>> crop = PreprocessConfig(near_band_angle_rad=1.5)  # the test cloud has no image shape
>>> cfg = PipelineConfig(elevation=ElevationMapConfig(length_m=2.0, resolution_m=0.05,
...                                                   preprocess=crop))
>>> pipe = MappingPipeline(cfg)
>>> sensor = np.eye(4); sensor[:3, 3] = (-1.2, 0.0, 1.0)
>>> g = np.linspace(-0.6, 0.6, 60)
>>> xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
>>> pts = np.column_stack([xy[:, 0] + 1.2, xy[:, 1], np.full(len(xy), -1.0)])
>>> far = np.eye(4); far[0, 3] = -5.0
>>> state = RobotState(Header(), np.eye(4), np.zeros(6), far, far, left_contact=False,
...                    right_contact=False)
>>> out = pipe.process(PointCloudFrame(Header(), pts.astype(np.float32), sensor), state, 0.0)
>>> len(out.footholds) >= 1, sorted(out.latency_s)[:2]
(True, ['drift', 'map_update'])
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from foothold_api.config import check_positive
from foothold_api.errors import ConfigError, FootholdsError
from foothold_api.messages import ConvexFoothold, FootholdSet, Header, PointCloudFrame, RobotState
from mapping_service.drift import (
    DriftConfig,
    DriftCorrector,
    DriftEstimate,
    foot_patch_from_map,
    make_drift_corrector,
)
from mapping_service.elevation import ElevationMap, ElevationMapConfig, ElevationSnapshot
from mapping_service.elevation_image import GridGeometry, HeightGrid
from mapping_service.terrain_segmentation import (
    SegmentationResult,
    TerrainSegmentationConfig,
    TerrainSegmenter,
)

__all__ = [
    "PipelineConfig",
    "PipelineResult",
    "MappingPipeline",
    "PipelineInputError",
    "STAGES",
    "snapshot_to_grid",
    "stand_in_state",
    "pipeline_segmentation_config",
    "MIN_AREA_M2",
]

log = logging.getLogger(__name__)

#: Stage names of :attr:`PipelineResult.latency_s`, in execution order; ``total`` is their sum
#: plus the glue between them.
STAGES = ("drift", "map_update", "snapshot", "segmentation", "total")

#: How far below the sensor the feet of a stand-in state are put when a recording has no
#: robot state: far enough that no foot box meets any point (the boxes reach 0.5 m up).
_ABSENT_FEET_BELOW_M = 1000.0


#: Smallest region and ACD piece kept (m^2). The paper drops pieces under 0.1 m^2; the
#: built-in stepping stones (0.4 x 0.4 m) keep 0.3 x 0.3 = 0.09 m^2 inside the 5 cm margin,
#: so that filter removes every stone (measured on the built-in recording: coverage 0.28
#: with 0.1, 0.52 with 0.05, precision 1.0 with both). 0.05 m^2 still exceeds a Cassie-size
#: foot (about 0.2 x 0.05 m) by a factor of five.
MIN_AREA_M2 = 0.05


def pipeline_segmentation_config() -> TerrainSegmentationConfig:
    """The segmentation defaults with the pipeline's area filters (:data:`MIN_AREA_M2`)."""
    base = TerrainSegmentationConfig()
    return dataclasses.replace(
        base,
        regions=dataclasses.replace(base.regions, min_area_m2=MIN_AREA_M2),
        decomposition=dataclasses.replace(base.decomposition, min_piece_area_m2=MIN_AREA_M2))


class PipelineInputError(FootholdsError, ValueError):
    """The pipeline was called with malformed input (types, time going backwards)."""


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the whole pipeline (config section ``pipeline``).

    Attributes
    ----------
    elevation : ElevationMapConfig
        The map (and, inside it, the point-cloud crop). The default 4 m at
        0.025 m is 160 x 160 cells: the paper's 4 m map (ANCHOR_FACTS,
        "Perception") at the resolution the issue's latency target names.
    drift : DriftConfig
        Which corrector runs (smoother, the paper's rule, none).
    segmentation : TerrainSegmentationConfig
        Filters, steppability, regions, decomposition and id tracking. The
        segmentation defaults except for the area filters: regions and ACD
        pieces are kept from 0.05 m^2 instead of the paper's 0.1 m^2
        (:data:`MIN_AREA_M2`), see there.
    device : str
        Torch device of the map, ``"cpu"`` or ``"cuda"``.
    min_segment_valid_cells : int
        Segmentation is skipped (no footholds) while fewer map cells are
        valid: a handful of cells cannot hold a foothold of the 0.1 m^2
        minimum piece area and the filters need a few to fill from.
    max_footholds : int
        At most this many footholds per set, the largest first (protocol cap 256).
    """

    elevation: ElevationMapConfig = field(default_factory=ElevationMapConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    segmentation: TerrainSegmentationConfig = field(
        default_factory=lambda: pipeline_segmentation_config())
    device: str = "cpu"
    min_segment_valid_cells: int = 16
    max_footholds: int = FootholdSet.MAX_FOOTHOLDS

    def __post_init__(self) -> None:
        o = "PipelineConfig"
        for name, typ in (("elevation", ElevationMapConfig), ("drift", DriftConfig),
                          ("segmentation", TerrainSegmentationConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ConfigError(f"{o}.{name}: expected {typ.__name__}")
        if not isinstance(self.device, str) or not (self.device == "cpu"
                                                    or self.device.startswith("cuda")):
            raise ConfigError(f"{o}.device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        m = self.min_segment_valid_cells
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ConfigError(f"{o}.min_segment_valid_cells must be an int >= 1, got {m!r}")
        k = self.max_footholds
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= FootholdSet.MAX_FOOTHOLDS:
            raise ConfigError(f"{o}.max_footholds must be an int in [1, "
                              f"{FootholdSet.MAX_FOOTHOLDS}], got {k!r}")
        check_positive(o, "drift.patch_side_m", self.drift.patch_side_m)


@dataclass(frozen=True, eq=False)
class PipelineResult:
    """What one frame produced.

    Attributes
    ----------
    footholds : tuple of ConvexFoothold
        In ``odom``, drift-corrected, with persistent ids.
    map_stamp_ns : int
        Stamp of the frame the map now reflects.
    drift : DriftEstimate
        Offset applied before this frame's update (``offset_m``, ``sigma_m``).
    snapshot : ElevationSnapshot
        The map after the update (odom; axis 0 = x).
    grid : HeightGrid
        The same heights in the segmentation's grid convention.
    segmentation : SegmentationResult or None
        None when too few cells were valid to segment.
    latency_s : dict str -> float
        Seconds per stage (:data:`STAGES`).
    n_points_in, n_points_kept : int
        Points in the frame and points that survived the crop.
    """

    footholds: tuple[ConvexFoothold, ...]
    map_stamp_ns: int
    drift: DriftEstimate
    snapshot: ElevationSnapshot
    grid: HeightGrid
    segmentation: SegmentationResult | None
    latency_s: dict[str, float]
    n_points_in: int
    n_points_kept: int


def snapshot_to_grid(snap: ElevationSnapshot) -> HeightGrid:
    """The map snapshot as a :class:`HeightGrid` (rows along +x, columns along +y, NaN invalid).

    >>> from mapping_service.elevation import ElevationMap, ElevationMapConfig
    >>> g = snapshot_to_grid(ElevationMap(ElevationMapConfig(2.0, 0.5)).snapshot())
    >>> g.geometry.cell_center(0, 0).tolist(), g.geometry.row_axis
    ([-0.75, -0.75], (1.0, 0.0))
    """
    geom = GridGeometry.lower_corner(snap.shape, snap.resolution_m, snap.origin_xy_m)
    return HeightGrid(np.asarray(snap.height_m, dtype=np.float64), geom)


def stand_in_state(frame: PointCloudFrame) -> RobotState:
    """A ``RobotState`` for a recording without one: base at the sensor, feet far below.

    The map recentres on the base xy; the feet sit ``1000 m`` under the sensor
    so the foot-box crop removes nothing, and both feet are out of contact so
    the drift corrector is never fed.
    """
    base = np.array(frame.sensor_pose, dtype=np.float64)
    feet = base.copy()
    feet[2, 3] -= _ABSENT_FEET_BELOW_M
    return RobotState(Header(stamp_ns=frame.header.stamp_ns, frame_id=frame.header.frame_id),
                      base, np.zeros(6), feet, feet.copy(), stance="left",
                      left_contact=False, right_contact=False)


class MappingPipeline:
    """Depth frames and robot states in, drift-corrected footholds out (see the module docstring).

    Parameters
    ----------
    config : PipelineConfig, optional
    timer : callable () -> float
        Seconds, used only to measure stage latency (``time.perf_counter``).
    """

    def __init__(self, config: PipelineConfig | None = None, *,
                 timer: Callable[[], float] = time.perf_counter) -> None:
        self.config = config if config is not None else PipelineConfig()
        if not isinstance(self.config, PipelineConfig):
            raise ConfigError(f"config: expected PipelineConfig, got {type(config).__name__}")
        self._timer = timer
        self.map = ElevationMap(self.config.elevation, device=self.config.device)
        self.segmenter = TerrainSegmenter(self.config.segmentation)
        self.drift: DriftCorrector = make_drift_corrector(self.config.drift)
        self.reset()

    def reset(self) -> None:
        """Forget the map, the drift estimate and the segmentation history."""
        self.map.reset()
        self.segmenter.reset()
        self.drift.reset()
        self._applied_m = 0.0
        self._last_t: float | None = None
        self._last_stance: str | None = None
        self.frames_processed = 0

    @property
    def applied_offset_m(self) -> float:
        """Total drift shift applied to the stored map so far (m)."""
        return self._applied_m

    # ------------------------------------------------------------------ stages

    def _update_drift(self, state: RobotState | None, t_s: float) -> DriftEstimate:
        if state is None:
            return self.drift.estimate
        side = state.stance
        contact = state.left_contact if side == "left" else state.right_contact
        if not contact:
            return self.drift.estimate
        touchdown = self._last_stance is not None and side != self._last_stance
        self._last_stance = side
        pose = state.left_foot_pose if side == "left" else state.right_foot_pose
        foot = np.asarray(pose[:3, 3], dtype=np.float64)
        patch = foot_patch_from_map(self.map, foot[:2], side_m=self.config.drift.patch_side_m,
                                    map_shift_m=self._applied_m)
        est = self.drift.update(t_s, side, foot, touchdown, patch)
        delta = est.offset_m - self._applied_m
        if delta != 0.0 and math.isfinite(delta):
            self.map.shift_heights(delta)
            self._applied_m = est.offset_m
        return est

    def process(self, frame: PointCloudFrame, state: RobotState | None, t_s: float
                ) -> PipelineResult:
        """Run every stage on one frame.

        Parameters
        ----------
        frame : PointCloudFrame
            Points in the sensor frame and ``T_odom_sensor``.
        state : RobotState or None
            The newest state estimate at (or before) the frame; None for a
            recording without states (no foot crop, no drift correction; the
            map follows the sensor).
        t_s : float
            Stamp of the frame, seconds; must not decrease.

        Returns
        -------
        PipelineResult

        Raises
        ------
        PipelineInputError
            Wrong types, non-finite or decreasing ``t_s``.
        """
        if not isinstance(frame, PointCloudFrame):
            raise PipelineInputError(f"frame: expected PointCloudFrame, got "
                                     f"{type(frame).__name__}")
        if state is not None and not isinstance(state, RobotState):
            raise PipelineInputError(f"state: expected RobotState or None, got "
                                     f"{type(state).__name__}")
        t = float(t_s)
        if not math.isfinite(t):
            raise PipelineInputError(f"t_s must be finite, got {t_s!r}")
        if self._last_t is not None and t < self._last_t:
            raise PipelineInputError(f"t_s went backwards: {t} < {self._last_t}")
        clock = self._timer
        lat: dict[str, float] = {}
        t0 = clock()
        est = self._update_drift(state, t)
        t1 = clock()
        lat["drift"] = t1 - t0
        stats = self.map.update(frame, state if state is not None else stand_in_state(frame), t)
        self._last_t = t
        t2 = clock()
        lat["map_update"] = t2 - t1
        snap = self.map.snapshot()
        grid = snapshot_to_grid(snap)
        t3 = clock()
        lat["snapshot"] = t3 - t2
        seg: SegmentationResult | None = None
        footholds: tuple[ConvexFoothold, ...] = ()
        if int(snap.valid.sum()) >= self.config.min_segment_valid_cells:
            seg = self.segmenter.process(grid)
            fl = seg.footholds
            if len(fl) > self.config.max_footholds:
                order = sorted(range(len(fl)), key=lambda i: -fl[i].area_m2)
                keep = sorted(order[: self.config.max_footholds])
                fl = [fl[i] for i in keep]
            footholds = tuple(fl)
        else:
            self.segmenter.reset()
        t4 = clock()
        lat["segmentation"] = t4 - t3
        lat["total"] = t4 - t0
        self.frames_processed += 1
        return PipelineResult(footholds=footholds, map_stamp_ns=frame.header.stamp_ns,
                              drift=est, snapshot=snap, grid=grid, segmentation=seg,
                              latency_s=lat, n_points_in=stats.n_input,
                              n_points_kept=stats.n_kept)
