"""Built-in recordings: generated on first use from a seed, cached, never downloaded.

Each built-in recording is a :class:`~datasets.sim_recording.RecordingConfig`
(terrain, duration, camera, seed). :func:`builtin_recording` returns the path
of the recording, simulating and recording it the first time into the cache
directory ``$FOOTHOLDS_CACHE`` (default ``~/.cache/footholds``), under
``recordings/<name>-seed<seed>-<digest>`` where the digest covers the
configuration and the footholds version, so a change of either makes a new
recording instead of reusing a stale one. Generation writes into a private
temporary folder and renames it into place, so concurrent first uses (two
test workers) neither see a half-written recording nor clash.

Examples
--------
>>> sorted(BUILTIN)
['curb', 'flat', 'random', 'slope', 'stairs', 'stepping_stones']
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable

from datasets.errors import DatasetError
from datasets.readers import RosbagReader
from datasets.sim_recording import RecordingConfig, record_simulation

__all__ = ["BUILTIN", "cache_dir", "builtin_recording", "open_builtin"]

log = logging.getLogger(__name__)

#: The built-in recordings: short walks at the closed-loop camera resolution.
BUILTIN: dict[str, RecordingConfig] = {
    "flat": RecordingConfig(terrain="flat", seconds=6.0),
    # Issue 7's demo set: curb 9 cm up and down, stairs 15 cm x 0.5 m up and down.
    "curb": RecordingConfig(terrain="curb", seconds=8.0, terrain_params={"direction": "up_down"}),
    "stairs": RecordingConfig(terrain="stairs", seconds=13.0,
                              terrain_params={"rise_m": 0.15, "tread_m": 0.5, "n_steps": 3,
                                              "direction": "up_down"}),
    # Stones as in issue 9's walking benchmark (sides 0.5-0.7 m, 0.2 m gaps), +-5 cm heights.
    "stepping_stones": RecordingConfig(
        terrain="stepping_stones", terrain_seed=0, seconds=10.0,
        terrain_params={"stone_length_m": 0.55, "stone_width_m": 0.55, "gap_x_m": 0.2,
                        "gap_y_m": 0.2, "height_jitter_m": 0.05}),
    "slope": RecordingConfig(terrain="slope", seconds=8.0),
    "random": RecordingConfig(terrain="random", terrain_seed=0, seconds=12.0),
}


def cache_dir() -> pathlib.Path:
    """``$FOOTHOLDS_CACHE`` or ``~/.cache/footholds``."""
    env = os.environ.get("FOOTHOLDS_CACHE")
    return pathlib.Path(env).expanduser() if env else pathlib.Path.home() / ".cache" / "footholds"


def _digest(cfg: RecordingConfig) -> str:
    import footholds

    text = json.dumps({"config": dataclasses.asdict(cfg), "version": footholds.__version__},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def builtin_recording(
    name: str,
    *,
    seed: int = 0,
    cache: str | pathlib.Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> pathlib.Path:
    """Path of a built-in recording, generating it on first use.

    Parameters
    ----------
    name : str
        A key of :data:`BUILTIN`.
    seed : int
        Seed of the drift and camera noise (the terrain's own seed is part
        of the built-in configuration).
    cache : path-like, optional
        Cache directory (default :func:`cache_dir`).
    progress : callable(done, total), optional
        Progress callback while generating.

    Raises
    ------
    DatasetError
        Unknown name, or the cache directory cannot be written.
    """
    if name not in BUILTIN:
        raise DatasetError(f"unknown built-in recording {name!r}; valid: {sorted(BUILTIN)}")
    cfg = dataclasses.replace(BUILTIN[name], seed=seed)
    root = (pathlib.Path(cache) if cache is not None else cache_dir()) / "recordings"
    final = root / f"{name}-seed{seed}-{_digest(cfg)}"
    if (final / "metadata.yaml").is_file():
        return final
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = pathlib.Path(tempfile.mkdtemp(prefix=".generating-", dir=root))
    except OSError as exc:
        raise DatasetError(f"{root}: cannot create the recording cache: {exc}") from None
    try:
        log.info("generating built-in recording %s (seed %d) into %s", name, seed, final)
        # Record under the final name inside the private folder: rosbag2 stores the
        # storage file's name, so the bytes do not depend on the temporary path.
        record_simulation(tmp / final.name, cfg, progress=progress)
        try:
            os.rename(tmp / final.name, final)
        except OSError:
            if not (final / "metadata.yaml").is_file():
                raise
            log.info("%s was generated concurrently; using that one", final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def open_builtin(name: str, *, seed: int = 0, cache: str | pathlib.Path | None = None
                 ) -> RosbagReader:
    """A :class:`~datasets.readers.RosbagReader` of a built-in recording."""

    return RosbagReader(builtin_recording(name, seed=seed, cache=cache))
