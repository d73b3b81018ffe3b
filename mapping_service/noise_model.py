"""Depth-dependent sensor noise model of a structured-light depth camera.

The model is the one ANYbotics' elevation_mapping uses for structured-light
sensors (its ``StructuredLightSensorProcessor``; Fankhauser et al. 2014,
"Robot-Centric Elevation Mapping with Uncertainty Estimates", and Nguyen et
al. 2012 for the quadratic form): in the sensor frame the noise is
independent along the optical axis (the "normal" direction) and across it,
with standard deviations

.. math::

    \\sigma_n(d) = a + b (d - c)^2, \\qquad \\sigma_l(d) = k d,

where ``d`` is the depth along the optical axis. The coefficients for an
Intel RealSense D435, as shipped with that package, are
``a = 0.000611 m``, ``b = 0.003587 1/m``, ``c = 0.3515 m`` and
``k = 0.01576`` (``ANCHOR_FACTS.md``).

The map needs only the variance of a point's *height* in ``odom``: rotating
the diagonal sensor covariance ``diag(sigma_n^2, sigma_l^2, sigma_l^2)`` (x
is the optical axis in :class:`foothold_api.messages.PointCloudFrame`) by
``R = R_odom_sensor`` and taking the zz entry gives

.. math::

    \\sigma_z^2 = \\sigma_n^2 R_{zx}^2 + \\sigma_l^2 (1 - R_{zx}^2),

because the rows of ``R`` have unit norm. ``R_zx`` is one number per frame,
so the per-point cost is a few multiply-adds.

Examples
--------
>>> import torch
>>> m = StructuredLightNoise()
>>> round(float(m.sigma_normal_m(torch.tensor(1.0))), 6)
0.00212
>>> v = m.height_variance_m2(torch.tensor([1.0]), r_zx=1.0)  # optical axis vertical
>>> round(float(v[0]) ** 0.5, 6)
0.00212
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from foothold_api.config import check_nonnegative, check_range

__all__ = ["StructuredLightNoise"]


@dataclass(frozen=True)
class StructuredLightNoise:
    """Coefficients of the structured-light noise model (defaults: RealSense D435).

    Attributes
    ----------
    normal_a_m : float
        Constant term ``a`` of the optical-axis standard deviation, metres.
    normal_b_per_m : float
        Quadratic coefficient ``b``, 1/m.
    normal_c_m : float
        Depth ``c`` of the quadratic's vertex, metres.
    lateral_factor : float
        ``k`` in ``sigma_l = k d`` (dimensionless); 0 ignores lateral noise.
    scale : float
        Multiplies both standard deviations, to account for a sensor that is
        noisier than the datasheet model (1 keeps the cited values).
    """

    normal_a_m: float = 0.000611
    normal_b_per_m: float = 0.003587
    normal_c_m: float = 0.3515
    lateral_factor: float = 0.01576
    scale: float = 1.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_nonnegative(o, "normal_a_m", self.normal_a_m)
        check_nonnegative(o, "normal_b_per_m", self.normal_b_per_m)
        check_range(o, "normal_c_m", self.normal_c_m, -100.0, 100.0)
        check_nonnegative(o, "lateral_factor", self.lateral_factor)
        check_range(o, "scale", self.scale, 1e-6, 1e6)
        if self.normal_a_m == 0.0 and self.normal_b_per_m == 0.0 and self.lateral_factor == 0.0:
            raise ValueError(f"{o}: the model must have some noise (a, b or k > 0)")

    def sigma_normal_m(self, depth_m: torch.Tensor) -> torch.Tensor:
        """Standard deviation along the optical axis at ``depth_m`` (any shape), metres."""
        return self.scale * (self.normal_a_m + self.normal_b_per_m * (depth_m - self.normal_c_m)
                             ** 2)

    def sigma_lateral_m(self, depth_m: torch.Tensor) -> torch.Tensor:
        """Standard deviation across the optical axis at ``depth_m``, metres."""
        return (self.scale * self.lateral_factor) * depth_m

    def height_variance_m2(self, depth_m: torch.Tensor, r_zx: float, *,
                           out: torch.Tensor | None = None) -> torch.Tensor:
        """Variance of a point's odom height, m^2.

        Parameters
        ----------
        depth_m : (N,) tensor
            Depth of each point along the optical axis, metres.
        r_zx : float
            Entry (z, x) of ``R_odom_sensor``: the odom-vertical component of
            the optical axis (-1 looking straight down).
        out : (N,) tensor, optional
            Where to write the result (same dtype and device as ``depth_m``,
            not overlapping it); a new tensor when None.

        Returns
        -------
        (N,) tensor
            ``sigma_n^2 R_zx^2 + sigma_l^2 (1 - R_zx^2)``, computed in four
            passes over the points as ``s^2 + k^2 d^2`` with
            ``s = |R_zx| sigma_n`` (the factor folded into the coefficients).
        """
        alpha = min(max(float(r_zx) ** 2, 0.0), 1.0)
        root = alpha**0.5 * self.scale
        kl2 = (self.scale * self.lateral_factor) ** 2 * (1.0 - alpha)
        if out is None:
            out = torch.empty_like(depth_m)
        a = torch.tensor(root * self.normal_a_m, dtype=depth_m.dtype, device=depth_m.device)
        torch.sub(depth_m, self.normal_c_m, out=out)
        torch.addcmul(a, out, out, value=root * self.normal_b_per_m, out=out)  # |R_zx| sigma_n
        out.mul_(out)
        if kl2 > 0.0:
            out.addcmul_(depth_m, depth_m, value=kl2)
        return out
