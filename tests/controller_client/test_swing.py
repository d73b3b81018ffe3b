"""Swing spline: waypoints, boundary conditions, smoothness and minimum snap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.linalg import null_space

from controller_client.swing import SwingConfig, SwingTrajectory, min_snap_two_segments
from foothold_api.errors import ConfigError


def _deriv(c: np.ndarray, t: float, d: int) -> float:
    return float(sum(c[k] * math.perm(k, d) * t ** (k - d) for k in range(d, 8)))


def test_waypoints_and_boundary_conditions() -> None:
    cfg = SwingConfig(target_offset_z_m=0.0, step_up_mid_fraction=0.5)  # the authors' rule
    start, target = np.array([0.1, 0.15, 0.0]), np.array([0.5, 0.12, 0.15])
    tr = SwingTrajectory.plan(start, target, 0.32, cfg)
    p0, v0, a0 = tr.evaluate(0.0)
    np.testing.assert_allclose(p0, start, atol=1e-12)
    np.testing.assert_allclose(v0, 0.0, atol=1e-10)
    np.testing.assert_allclose(a0, 0.0, atol=1e-8)
    p1, _, _ = tr.evaluate(0.16)
    np.testing.assert_allclose(p1, tr.mid, atol=1e-10)
    p2, v2, a2 = tr.evaluate(0.32)
    np.testing.assert_allclose(p2, target, atol=1e-10)
    np.testing.assert_allclose(v2, [0, 0, cfg.end_velocity_z_mps], atol=1e-9)
    np.testing.assert_allclose(a2, 0.0, atol=1e-7)
    # stepping up 15 cm: mid raised by apex + 0.4 h along the step normal
    step = target - start
    horiz = np.hypot(*step[:2])
    normal = np.array([-step[0] / horiz * step[2], -step[1] / horiz * step[2], horiz])
    normal /= np.linalg.norm(normal)
    expected = 0.5 * (start + target) + (0.14 + 0.4 * 0.15) * normal
    np.testing.assert_allclose(tr.mid, expected, atol=1e-12)


def test_junction_continuity_to_sixth_derivative() -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=(3, 2))
    c = min_snap_two_segments(w[0], w[1], w[2], 0.4, rng.normal(size=2), rng.normal(size=2))
    for k in range(2):
        for d in range(7):
            assert _deriv(c[0, :, k], 0.2, d) == pytest.approx(_deriv(c[1, :, k], 0.0, d),
                                                               abs=1e-6 * 10**d)


def test_minimum_snap_optimality_against_perturbations() -> None:
    """Any coefficient change that keeps the constraints raises the snap integral (quadrature)."""
    t_seg = 0.16
    w0, w1, w2 = np.array([0.0]), np.array([0.2]), np.array([0.3])
    c = min_snap_two_segments(w0, w1, w2, 2 * t_seg, np.zeros(1), np.array([-0.3]))
    x = np.concatenate([c[0, :, 0], c[1, :, 0]])

    def cost(xv: np.ndarray) -> float:
        return sum(quad(lambda t, s=s: _deriv(xv[8 * s:8 * s + 8], t, 4) ** 2, 0, t_seg)[0]
                   for s in range(2))

    rows = []
    for d in range(3):
        r = np.zeros(16)
        r[:8] = [math.perm(k, d) * 0.0 ** (k - d) if k >= d else 0 for k in range(8)]
        rows.append(r)
        r = np.zeros(16)
        r[8:] = [math.perm(k, d) * t_seg ** (k - d) if k >= d else 0 for k in range(8)]
        rows.append(r)
    r = np.zeros(16)
    r[:8] = [t_seg**k for k in range(8)]
    rows.append(r)
    for d in range(7):
        r = np.zeros(16)
        r[:8] = [math.perm(k, d) * t_seg ** (k - d) if k >= d else 0 for k in range(8)]
        r[8:] = [-(math.perm(k, d) * 0.0 ** (k - d)) if k >= d else 0 for k in range(8)]
        rows.append(r)
    ns = null_space(np.array(rows))
    base = cost(x)
    rng = np.random.default_rng(2)
    for _ in range(20):
        dx = ns @ rng.normal(size=ns.shape[1])
        dx *= 1e-2 / np.linalg.norm(dx)
        assert cost(x + dx) > base


def test_bad_input() -> None:
    with pytest.raises(ConfigError):
        SwingConfig(end_velocity_z_mps=0.5)
    with pytest.raises(ConfigError):
        SwingConfig(step_down_edge_clearance_m=-0.01)
    with pytest.raises(ValueError):
        SwingTrajectory.plan(np.zeros(3), np.array([np.nan, 0, 0]), 0.3, SwingConfig())
    with pytest.raises(ValueError):
        min_snap_two_segments(np.zeros(1), np.zeros(1), np.zeros(1), 0.0, np.zeros(1),
                              np.zeros(1))


def test_mid_waypoint_fraction_when_stepping_up_only() -> None:
    cfg = SwingConfig(target_offset_z_m=0.0, step_up_mid_fraction=0.2)
    start = np.array([0.0, 0.1, 0.0])
    up = SwingTrajectory.plan(start, np.array([0.4, 0.1, 0.15]), 0.32, cfg)
    flat = SwingTrajectory.plan(start, np.array([0.4, 0.1, 0.0]), 0.32, cfg)
    down = SwingTrajectory.plan(start, np.array([0.4, 0.1, -0.15]), 0.32, cfg)
    step = np.array([0.4, 0.0, 0.15])
    normal = np.array([-step[2], 0.0, step[0]]) / np.hypot(step[0], step[2])
    np.testing.assert_allclose(up.mid, start + 0.2 * step + (0.14 + 0.4 * 0.15) * normal,
                               atol=1e-12)
    np.testing.assert_allclose(flat.mid, [0.2, 0.1, 0.14], atol=1e-12)
    step_d = np.array([0.4, 0.0, -0.15])
    normal_d = np.array([0.15, 0.0, 0.4]) / np.hypot(0.4, 0.15)
    np.testing.assert_allclose(down.mid, start + 0.5 * step_d + (0.14 + 0.2 * 0.15) * normal_d,
                               atol=1e-12)
    # the foot rises before it moves forward: at a quarter of the swing it is lifted but
    # still behind where the symmetric rule has it
    sym = SwingTrajectory.plan(start, np.array([0.4, 0.1, 0.15]), 0.32,
                               SwingConfig(target_offset_z_m=0.0, step_up_mid_fraction=0.5))
    p_up, p_sym = up.evaluate(0.08)[0], sym.evaluate(0.08)[0]
    assert p_up[2] > 0.05 and p_up[0] < p_sym[0] - 0.03


def test_mid_time_fraction_places_the_waypoint_in_time() -> None:
    """With the junction at 0.3 T the spline passes w1 at 0.3 T, meets both ends, and stays
    smooth across the junction (the durations of the two segments differ)."""
    rng = np.random.default_rng(3)
    w = rng.normal(size=(3, 2))
    v0, v2 = rng.normal(size=2), rng.normal(size=2)
    c = min_snap_two_segments(w[0], w[1], w[2], 0.4, v0, v2, mid_time_fraction=0.3)
    t_a, t_b = 0.12, 0.28
    for k in range(2):
        assert _deriv(c[0, :, k], 0.0, 0) == pytest.approx(w[0, k], abs=1e-9)
        assert _deriv(c[0, :, k], 0.0, 1) == pytest.approx(v0[k], abs=1e-9)
        assert _deriv(c[0, :, k], t_a, 0) == pytest.approx(w[1, k], abs=1e-9)
        assert _deriv(c[1, :, k], t_b, 0) == pytest.approx(w[2, k], abs=1e-9)
        assert _deriv(c[1, :, k], t_b, 1) == pytest.approx(v2[k], abs=1e-8)
        for d in range(7):
            assert _deriv(c[0, :, k], t_a, d) == pytest.approx(_deriv(c[1, :, k], 0.0, d),
                                                               abs=1e-6 * 10**d)
    with pytest.raises(ValueError):
        min_snap_two_segments(w[0], w[1], w[2], 0.4, v0, v2, mid_time_fraction=1.0)


@pytest.mark.parametrize("x0,x2", [(1.392, 1.737), (1.215, 1.97), (1.0, 1.7), (1.39, 1.95),
                                   (1.25, 1.62), (1.0, 1.61)])
def test_step_over_a_known_edge_clears_the_nosing(x0: float, x2: float) -> None:
    """Stepping up 15 cm over a nosing at x = 1.5 (blade +-0.09 m, toe 2 cm to 40 cm from the
    riser, heel landing 2 cm to 45 cm past the nosing): the waypoint is the toe corner, its
    time the equal-acceleration split, and in dense samples the toe is never below the tread
    once past the riser and the sole never within 1.5 cm of the nosing above it."""
    cfg = SwingConfig(target_offset_z_m=0.0)
    start, target = np.array([x0, 0.1, 0.0]), np.array([x2, 0.1, 0.15])
    edge = np.array([1.5, 0.1, 0.15])
    tr = SwingTrajectory.plan(start, target, 0.32, cfg, edge)
    np.testing.assert_allclose(tr.mid, [1.5 - cfg.edge_toe_offset_m, 0.1,
                                        0.15 + cfg.edge_clearance_m], atol=1e-12)
    l1, l2 = np.linalg.norm(tr.mid - start) ** 0.5, np.linalg.norm(target - tr.mid) ** 0.5
    lo, hi = cfg.edge_mid_time_bounds
    assert tr.mid_time_s == pytest.approx(0.32 * min(hi, max(lo, l1 / (l1 + l2))))
    np.testing.assert_allclose(tr.evaluate(tr.mid_time_s)[0], tr.mid, atol=1e-9)
    p_end, v_end, _ = tr.evaluate(0.32)
    np.testing.assert_allclose(p_end, target, atol=1e-9)
    np.testing.assert_allclose(v_end, [0, 0, cfg.end_velocity_z_mps], atol=1e-8)
    p = np.array([tr.evaluate(t)[0] for t in np.linspace(0.0, 0.32, 3201)])
    toe_past = p[:, 0] + 0.09 >= 1.5
    over = toe_past & (p[:, 0] - 0.09 <= 1.5)
    assert p[toe_past, 2].min() >= 0.15 - 1e-9
    assert p[over, 2].min() >= 0.15 + 0.015
    # without an edge the authors' rule applies; an edge behind the start is ignored
    assert SwingTrajectory.plan(start, target, 0.32, cfg).mid_time_s == pytest.approx(0.16)
    behind = SwingTrajectory.plan(start, target, 0.32, cfg, np.array([x0 - 0.1, 0.1, 0.15]))
    assert behind.mid_time_s == pytest.approx(0.16)


@pytest.mark.parametrize("x0,x2", [(1.39, 1.61), (1.2, 1.75), (1.0, 1.7), (1.3, 1.95)])
def test_step_down_over_a_known_edge_clears_the_nosing(x0: float, x2: float) -> None:
    """Stepping down 15 cm off a nosing at x = 1.5: the waypoint is the heel corner (0.12 m past
    the nosing, not past the target), and in dense samples the heel (-0.09 m) is never below
    the upper face while it is still over it."""
    cfg = SwingConfig(target_offset_z_m=0.0)
    start, target = np.array([x0, -0.1, 0.15]), np.array([x2, -0.1, 0.0])
    tr = SwingTrajectory.plan(start, target, 0.32, cfg, np.array([1.5, -0.1, 0.15]))
    np.testing.assert_allclose(tr.mid, [min(1.5 + cfg.edge_toe_offset_m, x2), -0.1,
                                        0.15 + 0.08], atol=1e-12)  # step_down_edge_clearance_m
    same = SwingConfig(target_offset_z_m=0.0, step_down_edge_clearance_m=None)
    assert SwingTrajectory.plan(start, target, 0.32, same, np.array([1.5, -0.1, 0.15])).mid[
        2] == pytest.approx(0.15 + same.edge_clearance_m)
    np.testing.assert_allclose(tr.evaluate(0.32)[0], target, atol=1e-9)
    p = np.array([tr.evaluate(t)[0] for t in np.linspace(0.0, 0.32, 3201)])
    heel_over = p[:, 0] - 0.09 <= 1.5
    assert p[heel_over, 2].min() >= 0.15 - 1e-9
