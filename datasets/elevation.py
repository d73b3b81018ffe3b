"""Elevation images as dataset frames: grey-level PNGs and ``.npy`` height arrays.

PNG: ``height = offset + scale * grey / 255`` with the grey level read as
OpenCV's grey-scale conversion does (the convex_plane_decomposition image
loader), layout as :class:`~datasets.frames.ElevationGrid`. The resolution
and height scale come from the arguments or, when not given, from a
``terrain_specs.json`` beside the image (the format of the shared
validation data: ``resolution_m`` at the top level and
``files[<name>].height_scale_m`` or a top-level ``height_scale_m``).

``.npy``: a 2-D float array of heights in metres (NaN for unknown), same
layout; the resolution from the argument or a sidecar ``<name>.json``
holding ``{"resolution_m": ...}``.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import numpy as np

from datasets.errors import DatasetError
from datasets.frames import ElevationGrid

__all__ = ["read_elevation_image"]


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _specs(path: pathlib.Path) -> tuple[float | None, float | None]:
    """(resolution_m, height_scale_m) from a terrain_specs.json beside ``path``."""
    spec_path = path.parent / "terrain_specs.json"
    if not spec_path.is_file():
        return None, None
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{spec_path}: cannot read: {exc}") from None
    res = _number(spec.get("resolution_m"))
    entry = spec.get("files", {}).get(path.name)
    scale = _number(entry.get("height_scale_m")) if isinstance(entry, dict) else None
    if scale is None:
        scale = _number(spec.get("height_scale_m"))
    return res, scale


def read_elevation_image(
    path: str | pathlib.Path,
    *,
    resolution_m: float | None = None,
    height_scale_m: float | None = None,
    height_offset_m: float = 0.0,
    alpha_as_nan: bool = False,
) -> ElevationGrid:
    """Read one elevation image.

    Parameters
    ----------
    path : path-like
        ``.png`` (8- or 16-bit grey, RGB or RGBA) or ``.npy``.
    resolution_m : float, optional
        Cell size; else from the specs / sidecar file.
    height_scale_m : float, optional
        PNG only: height of full white (``grey / max_grey * scale``).
    height_offset_m : float
        Added to every height.
    alpha_as_nan : bool
        PNG only: alpha < 0.5 marks unknown cells.

    Raises
    ------
    DatasetError
        Unreadable file, or resolution / scale neither given nor found.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix == ".png":
        import cv2

        spec_res, spec_scale = _specs(p)
        res = resolution_m if resolution_m is not None else spec_res
        scale = height_scale_m if height_scale_m is not None else spec_scale
        if scale is None:
            raise DatasetError(f"{p}: height scale unknown: pass height_scale_m (no numeric "
                               f"height_scale_m for it in a terrain_specs.json beside it)")
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"{p}: not a readable PNG (damaged or truncated)")
        full = 65535.0 if raw.dtype == np.uint16 else 255.0
        if raw.ndim == 2:
            grey = raw.astype(np.float64)
        else:
            conv = cv2.COLOR_BGRA2GRAY if raw.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            grey = cv2.cvtColor(raw, conv).astype(np.float64)
        heights = height_offset_m + scale * grey / full
        if alpha_as_nan and raw.ndim == 3 and raw.shape[2] == 4:
            heights[raw[:, :, 3].astype(np.float64) / full < 0.5] = np.nan
    elif suffix == ".npy":
        res = resolution_m
        side = p.with_suffix(".json")
        if res is None and side.is_file():
            try:
                res = _number(json.loads(side.read_text()).get("resolution_m"))
            except (OSError, json.JSONDecodeError, AttributeError) as exc:
                raise DatasetError(f"{side}: cannot read: {exc}") from None
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise DatasetError(f"{p}: not a readable .npy file: {exc}") from None
        if arr.ndim != 2 or arr.dtype.kind not in "fiu":
            raise DatasetError(f"{p}: expected a 2-D numeric array, got {arr.dtype} {arr.shape}")
        heights = arr.astype(np.float64) + height_offset_m
    else:
        raise DatasetError(f"{p}: expected a .png or .npy elevation image")
    if res is None:
        raise DatasetError(f"{p}: resolution unknown: pass resolution_m")
    return ElevationGrid(heights, res)
