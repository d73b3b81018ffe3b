"""Ideal-terrain foothold source: a known terrain's exact convex footholds.

The paper's simulation experiments give the controller "ideal terrain
information": the exact steppable faces, cropped to a window around the
robot. :class:`TruthSource` does that for a :class:`sim.terrain.Terrain`
(pure geometry), so the service, the wire and the controller can be tested
against exact ground truth before any perception runs.

Examples
--------
>>> import numpy as np
>>> from foothold_api.messages import Header, RobotState
>>> from sim.terrain import make_terrain
>>> src = TruthSource(make_terrain("stairs"), TruthSourceConfig(window_half_size_m=1.0))
>>> src.update(0) is None
True
>>> pose = np.eye(4); pose[:3, 3] = (1.2, 0.0, 0.85)
>>> src.on_robot_state(RobotState(Header(stamp_ns=5), pose, np.zeros(6), np.eye(4), np.eye(4)))
>>> upd = src.update(10)
>>> upd.map_stamp_ns, [round(float(f.vertices[0, 2]), 2) for f in upd.footholds]
(5, [0.0, 0.15])
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from foothold_api.config import check_nonnegative, check_positive
from foothold_api.errors import ConfigError
from foothold_api.messages import FootholdSet, PointCloudFrame, RobotState
from mapping_service.service import SourceUpdate

if TYPE_CHECKING:
    from sim.terrain import Terrain

__all__ = ["TruthSourceConfig", "TruthSource", "terrain_from_spec"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TruthSourceConfig:
    """Settings of the ideal-terrain source.

    Parameters
    ----------
    window_half_size_m : float
        Half side of the square crop around the robot base, metres. 1.5 m
        matches the 3 m square map of the authors' later perception set-up
        (ANCHOR_FACTS, "Perception: map 4 m square ... later 3 m").
    max_footholds : int
        At most this many footholds per set, the nearest to the robot
        first when there are more (protocol cap: 256).
    min_area_m2 : float
        Clipped pieces with a smaller xy area are dropped.
    """

    window_half_size_m: float = 1.5
    max_footholds: int = FootholdSet.MAX_FOOTHOLDS
    min_area_m2: float = 1e-6

    def __post_init__(self) -> None:
        o = "TruthSourceConfig"
        check_positive(o, "window_half_size_m", self.window_half_size_m)
        check_nonnegative(o, "min_area_m2", self.min_area_m2)
        m = self.max_footholds
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= FootholdSet.MAX_FOOTHOLDS:
            raise ConfigError(
                f"{o}.max_footholds must be an integer in [1, {FootholdSet.MAX_FOOTHOLDS}], "
                f"got {m!r}"
            )


class TruthSource:
    """Serves the exact footholds of ``terrain`` in a window around the robot base.

    The window follows the xy position of the newest ``RobotState``'s base
    pose; footholds carry the terrain's face ids (stable) and are in the
    terrain frame, which is ``odom`` for an estimator without drift.

    Parameters
    ----------
    terrain : sim.terrain.Terrain
    config : TruthSourceConfig
    """

    name = "truth"

    def __init__(self, terrain: Terrain, config: TruthSourceConfig | None = None) -> None:
        self.terrain = terrain
        self.config = config or TruthSourceConfig()
        self._center_xy: np.ndarray | None = None
        self._stamp_ns: int | None = None
        self.point_clouds_ignored = 0

    def on_robot_state(self, state: RobotState) -> None:
        """Move the window to the state's base xy (older stamps are ignored)."""
        if self._stamp_ns is not None and state.header.stamp_ns < self._stamp_ns:
            log.debug("ignoring an out-of-order RobotState (%d < %d)", state.header.stamp_ns,
                      self._stamp_ns)
            return
        self._center_xy = np.array(state.base_pose[:2, 3], dtype=np.float64)
        self._stamp_ns = state.header.stamp_ns

    def on_point_cloud(self, frame: PointCloudFrame) -> None:
        """Depth data is not needed when the terrain is known; counted and dropped."""
        self.point_clouds_ignored += 1

    def newest_data_ns(self) -> int | None:
        """Stamp of the newest state (None before any)."""
        return self._stamp_ns

    def update(self, now_ns: int) -> SourceUpdate | None:
        """The cropped exact footholds, or None before the first state."""
        if self._center_xy is None or self._stamp_ns is None:
            return None
        cfg = self.config
        fl = self.terrain.footholds_in_window(self._center_xy, cfg.window_half_size_m,
                                              min_area_m2=cfg.min_area_m2)
        if len(fl) > cfg.max_footholds:
            c = self._center_xy
            dist = [math.dist(np.mean(f.vertices[:, :2], axis=0), c) for f in fl]
            keep = sorted(np.argsort(dist, kind="stable")[: cfg.max_footholds])
            fl = [fl[i] for i in keep]
        return SourceUpdate(footholds=tuple(fl), map_stamp_ns=self._stamp_ns)

    def reset(self) -> None:
        """Forget the robot position."""
        self._center_xy = None
        self._stamp_ns = None


def terrain_from_spec(spec: str, params: dict[str, object] | None = None) -> Terrain:
    """The terrain named by a ``--source`` spec.

    Parameters
    ----------
    spec : str
        ``"truth:NAME"`` for a built-in terrain (``stairs``, ``curb``, ...)
        or ``"truth:PATH.json"`` for a terrain saved with ``Terrain.to_json``.
    params : dict, optional
        Generator parameters for a built-in terrain (``rise_m``, ...).

    Raises
    ------
    ConfigError
        On an unknown spec, name or parameter.
    """
    from sim.terrain import Terrain, make_terrain

    kind, _, arg = spec.partition(":")
    if kind != "truth" or not arg:
        raise ConfigError(f"source {spec!r}: expected 'truth:NAME' or 'truth:FILE.json'")
    if arg.endswith(".json"):
        if params:
            raise ConfigError("terrain parameters apply to built-in terrains, not JSON files")
        try:
            with open(arg, encoding="utf-8") as f:
                return Terrain.from_json(f.read())
        except OSError as exc:
            raise ConfigError(f"source {spec!r}: {exc}") from exc
    return make_terrain(arg, **(params or {}))
