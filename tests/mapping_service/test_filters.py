"""Height-map filters against SciPy references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError
from mapping_service.filters import FilterConfig, apply_filters, fill_invalid

OFF = dict(median_kernel_cells=0, erosion_kernel_cells=0, gaussian_sigma_cells=0.0)


def _plane(shape: tuple[int, int]) -> np.ndarray:
    i, j = np.mgrid[: shape[0], : shape[1]].astype(float)
    return 0.3 + 0.01 * i - 0.02 * j


def test_inpaint_fills_holes_in_a_plane() -> None:
    rng = np.random.default_rng(0)
    truth = _plane((40, 40))
    h = truth.copy()
    holes = rng.random(h.shape) < 0.1
    h[10:14, 20:25] = np.nan
    h[holes] = np.nan
    out = fill_invalid(h, "inpaint", 3)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[np.isfinite(h)], h[np.isfinite(h)])
    # Inpainting interpolates from nearby values: close to the plane.
    assert np.abs(out - truth).max() < 0.05


def test_nearest_fill_is_the_nearest_valid_cell() -> None:
    rng = np.random.default_rng(1)
    h = rng.normal(size=(15, 17))
    mask = rng.random(h.shape) < 0.3
    h[mask] = np.nan
    out = fill_invalid(h, "nearest")
    vi, vj = np.nonzero(~mask)
    for i, j in zip(*np.nonzero(mask), strict=True):
        d = (vi - i) ** 2 + (vj - j) ** 2
        nearest = d == d.min()
        assert out[i, j] in set(h[vi[nearest], vj[nearest]])


def test_fill_errors() -> None:
    with pytest.raises(ValueError):
        fill_invalid(np.full((3, 3), np.nan))
    h = np.zeros((3, 3))
    h[1, 1] = np.nan
    with pytest.raises(ValueError):
        fill_invalid(h, "none")


def test_median_matches_scipy() -> None:
    rng = np.random.default_rng(2)
    h = rng.normal(scale=0.05, size=(30, 30)) + 1.0
    for k in (3, 5):
        cfg = FilterConfig(**{**OFF, "median_kernel_cells": k})
        out = apply_filters(h, cfg).denoised
        ref = ndimage.median_filter(h, size=k, mode="nearest")
        # OpenCV's border handling differs; compare the interior (float32 precision).
        r = k // 2
        np.testing.assert_allclose(out[r:-r, r:-r], ref[r:-r, r:-r], atol=1e-6)


def test_erosion_is_local_minimum() -> None:
    rng = np.random.default_rng(3)
    h = rng.normal(scale=0.1, size=(25, 25))
    out = apply_filters(h, FilterConfig(**{**OFF, "erosion_kernel_cells": 5})).smoothed
    ref = ndimage.minimum_filter(h, size=5, mode="nearest")
    np.testing.assert_allclose(out, ref, atol=1e-6)


def test_gaussian_matches_scipy() -> None:
    rng = np.random.default_rng(4)
    h = rng.normal(scale=0.1, size=(40, 40))
    out = apply_filters(h, FilterConfig(**{**OFF, "gaussian_sigma_cells": 1.5})).smoothed
    ref = ndimage.gaussian_filter(h, 1.5, mode="nearest", truncate=4.0)
    np.testing.assert_allclose(out[8:-8, 8:-8], ref[8:-8, 8:-8], atol=2e-3)


def test_median_removes_spike_and_keeps_plane() -> None:
    h = _plane((30, 30))
    h[15, 15] += 0.5
    out = apply_filters(h, FilterConfig(erosion_kernel_cells=0, gaussian_sigma_cells=0.0))
    np.testing.assert_allclose(out.denoised[2:-2, 2:-2], _plane((30, 30))[2:-2, 2:-2], atol=1e-5)


def test_valid_mask_and_input_errors() -> None:
    h = np.zeros((10, 10))
    h[2, 3] = np.nan
    out = apply_filters(h)
    assert not out.valid[2, 3] and out.valid.sum() == 99
    with pytest.raises(ValueError):
        apply_filters(np.zeros(5))
    h[0, 0] = np.inf
    with pytest.raises(ValueError):
        apply_filters(h)


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        FilterConfig(median_kernel_cells=4)
    with pytest.raises(ConfigError):
        FilterConfig(fill_method="magic")
    with pytest.raises(ConfigError):
        from_mapping(FilterConfig, {"median_kernel": 3})
