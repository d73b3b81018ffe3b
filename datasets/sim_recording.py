"""Record a simulated walk: scripted trajectory + simulated depth camera -> rosbag2/MCAP.

This is the one place where ``datasets`` drives the simulator (imported
lazily, so reading recordings never needs PyBullet). Everything is seeded:
one ``seed`` feeds, through :class:`numpy.random.SeedSequence`, the drift of
the state estimate and the camera noise; stamps are simulated time. The same
configuration therefore gives byte-identical recordings.

Examples
--------
>>> import tempfile, pathlib
>>> cfg = RecordingConfig(terrain="flat", seconds=0.1, width_px=16, height_px=9)
>>> out = pathlib.Path(tempfile.mkdtemp()) / "flat"
>>> record_simulation(out, cfg).frames_written
4
"""

from __future__ import annotations

import logging
import math
import pathlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datasets.errors import DatasetError
from datasets.recorder import Recorder
from foothold_api.config import check_nonnegative, check_positive, to_dict
from foothold_api.errors import ConfigError

__all__ = ["RecordingConfig", "record_simulation", "RECORDING_FORMAT"]

log = logging.getLogger(__name__)

#: ``format`` of the recording description on ``/footholds/recording_info``.
RECORDING_FORMAT = "footholds.recording/1"


@dataclass(frozen=True)
class RecordingConfig:
    """What to simulate and record.

    Parameters
    ----------
    terrain : str
        A built-in terrain of :func:`sim.terrain.make_terrain`.
    terrain_seed : int or None
        Seed of a seeded terrain (``stepping_stones``, ``random``); None
        keeps the generator's default.
    seconds : float
        Duration of the walk (simulated time).
    seed : int
        Seed of the estimate's drift and the camera noise.
    speed_mps : float
        Walking speed (the scripted walk's default, 0.4 m/s).
    camera_period_s : float
        Time between camera frames; an exact multiple of the 0.01 s state
        period (0.03 s: 33.3 Hz, near the D455's 30 Hz).
    width_px, height_px : int
        Camera resolution (160x90 closed-loop default, up to 848x480).
    noise : bool
        Camera noise model on (all parts at their defaults) or off.
    terrain_params : mapping str -> value
        Parameters of the terrain generator (for example ``rise_m``,
        ``tread_m``, ``direction`` of ``stairs``); unknown keys are rejected
        by :func:`sim.terrain.make_terrain` with the list of valid ones.
    """

    terrain: str = "stairs"
    terrain_seed: int | None = None
    seconds: float = 20.0
    seed: int = 0
    speed_mps: float = 0.4
    camera_period_s: float = 0.03
    width_px: int = 160
    height_px: int = 90
    noise: bool = True
    terrain_params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        o = "RecordingConfig"
        if not isinstance(self.terrain_params, dict) or not all(
            isinstance(k, str) for k in self.terrain_params
        ):
            raise ConfigError(f"{o}.terrain_params must be a mapping with string keys")
        if "seed" in self.terrain_params:
            raise ConfigError(f"{o}.terrain_params: set the seed with terrain_seed")
        if not isinstance(self.terrain, str) or not self.terrain:
            raise ConfigError(f"{o}.terrain must be a terrain name")
        check_nonnegative(o, "seconds", self.seconds)
        check_nonnegative(o, "speed_mps", self.speed_mps)
        check_positive(o, "camera_period_s", self.camera_period_s)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"{o}.seed must be an int >= 0, got {self.seed!r}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise ConfigError(f"{o}.{name} must be an int >= 2, got {v!r}")


def _camera_every(cfg: RecordingConfig, dt: float) -> int:
    n = cfg.camera_period_s / dt
    k = int(round(n))
    if k < 1 or abs(n - k) > 1e-9 * max(1.0, n):
        raise ConfigError(f"RecordingConfig.camera_period_s ({cfg.camera_period_s} s) must be a "
                          f"whole multiple of the state period ({dt} s)")
    return k


def record_simulation(
    out: str | pathlib.Path,
    config: RecordingConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> Recorder:
    """Simulate a scripted walk over a built-in terrain and record it.

    Parameters
    ----------
    out : path-like
        The rosbag2 directory to create.
    config : RecordingConfig, optional
    progress : callable(done, total), optional
        Called after each state sample (the CLI draws a progress bar with it).

    Returns
    -------
    Recorder
        The closed recorder (``frames_written``, ``states_written``).

    Raises
    ------
    ConfigError
        Bad configuration (unknown terrain or parameter...).
    DatasetError
        ``out`` exists.
    """
    import footholds
    from sim.biped import biped_model
    from sim.camera import CameraConfig, DepthCamera
    from sim.terrain import make_terrain
    from sim.trajectory import ScriptedWalk, WalkConfig, sensor_poses
    from sim.world import World

    cfg = config or RecordingConfig()
    out = pathlib.Path(out)
    if out.exists():
        raise DatasetError(f"{out}: exists already; recordings are never overwritten")
    params: dict[str, Any] = dict(cfg.terrain_params)
    if cfg.terrain_seed is not None:
        params["seed"] = cfg.terrain_seed
    terrain = make_terrain(cfg.terrain, **params)
    walk_cfg = WalkConfig(speed_mps=cfg.speed_mps)
    every = _camera_every(cfg, walk_cfg.time_step_s)
    cam_cfg = (CameraConfig(width_px=cfg.width_px, height_px=cfg.height_px) if cfg.noise
               else CameraConfig.ideal(width_px=cfg.width_px, height_px=cfg.height_px))
    walk_seq, cam_seq = np.random.SeedSequence(cfg.seed).spawn(2)
    walk = ScriptedWalk(terrain, walk_cfg, rng=np.random.default_rng(walk_seq))
    camera = DepthCamera(cam_cfg, rng=np.random.default_rng(cam_seq))
    model = biped_model()
    T_bc = np.asarray(model.T_base_camera, dtype=np.float64)
    info = {
        "format": RECORDING_FORMAT,
        "footholds_version": footholds.__version__,
        "recording": to_dict(cfg),
        "walk": to_dict(walk_cfg),
        "camera": to_dict(cam_cfg),
        "terrain_name": cfg.terrain,
    }
    n_total = int(math.floor(cfg.seconds / walk_cfg.time_step_s + 1e-9))
    rec = Recorder(out, T_base_sensor=T_bc, terrain_json=terrain.to_json(), info=info,
                   sensor_frame=model.camera_frame)
    with World(terrain) as world, rec:
        n_frames = 0
        for i, s in enumerate(walk.samples(cfg.seconds)):
            rec.write_state(s.estimated_state, s.true_state)
            if s.index % every == 0:
                T_true, T_est = sensor_poses(s, T_bc)
                frame = camera.capture(world, T_true, s.stamp_ns, seq=n_frames,
                                       T_odom_sensor=T_est, frame_id=model.camera_frame)
                rec.write_cloud(frame, T_true)
                n_frames += 1
            if progress is not None:
                progress(i + 1, n_total)
    log.info("recorded %s: %s, %.1f s, %d frames", out, cfg.terrain, cfg.seconds, n_frames)
    return rec

