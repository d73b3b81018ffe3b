"""Cyclic neighbours of polygon rings, shared by the segmentation stages."""

from __future__ import annotations

import numpy as np

__all__ = ["ring_next", "ring_prev"]


def ring_next(a: np.ndarray) -> np.ndarray:
    """``a`` rotated by one element: ``a[1], ..., a[-1], a[0]`` (faster than np.roll)."""
    return np.concatenate((a[1:], a[:1]))


def ring_prev(a: np.ndarray) -> np.ndarray:
    """``a[-1], a[0], ..., a[-2]``."""
    return np.concatenate((a[-1:], a[:-1]))
