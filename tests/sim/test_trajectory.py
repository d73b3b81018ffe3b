"""Scripted walks: feet on the true surface, timing, drift model, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foothold_api.errors import ConfigError
from sim.biped import biped_model
from sim.terrain import TERRAIN_NAMES, TerrainError, make_terrain
from sim.trajectory import ScriptedWalk, WalkConfig, sensor_poses

NO_DRIFT = dict(drift_sigma_xy_m_per_sqrt_s=0.0, drift_sigma_z_m_per_sqrt_s=0.0,
                touchdown_jump_m=0.0)

TERRAINS = [
    ("stairs_up_1m", make_terrain("stairs", rise_m=0.15, tread_m=1.0)),
    ("stairs_up_0.5m", make_terrain("stairs", rise_m=0.15, tread_m=0.5)),
    ("stairs_down", make_terrain("stairs", rise_m=0.15, tread_m=0.5, direction="down")),
    ("slope", make_terrain("slope", direction="up_down")),
    ("stones", make_terrain("stepping_stones", height_jitter_m=0.03, seed=1)),
    ("curb", make_terrain("curb", direction="up_down")),
    ("random", make_terrain("random", seed=3)),
]


def _foot_points(T: np.ndarray, half_len: float = 0.09) -> np.ndarray:
    """Toe, heel and midpoint of a foot pose."""
    return np.array([T[:3, 3] + s * half_len * T[:3, 0] for s in (1.0, -1.0, 0.0)])


@pytest.mark.parametrize(("name", "terrain"), TERRAINS, ids=[t[0] for t in TERRAINS])
def test_feet_on_true_surface_and_clear_in_swing(name: str, terrain) -> None:
    walk = ScriptedWalk(terrain, WalkConfig(speed_mps=0.7, time_step_s=0.02, **NO_DRIFT))
    faces = {f.face_id: f for f in terrain.faces()}
    n_contact = 0
    for s in walk.samples(duration_s=9.0):  # 6.3 m: past every feature
        st = s.true_state
        for side in ("left", "right"):
            T = st.foot_pose(side)
            pts = _foot_points(T)
            in_contact = st.left_contact if side == "left" else st.right_contact
            if in_contact:
                n_contact += 1
                # Toe, heel and midpoint on one steppable face; sole normal = face normal.
                assert np.all(terrain.is_on_steppable_face(pts, tol_m=1e-9)), (name, s.t_s)
                hs = terrain.height(pts[:, :2])
                np.testing.assert_allclose(pts[:, 2], hs, atol=1e-9)
                normals = [f.normal for f in faces.values()
                           if abs(f.height_at(T[:2, 3]) - T[2, 3]) < 1e-9]
                assert any(np.allclose(T[:3, 2], n, atol=1e-9) for n in normals)
            else:
                # Swinging: toe and heel stay above the terrain below them.
                hs = terrain.height(pts[:, :2])
                ok = np.isnan(hs) | (pts[:, 2] >= hs - 1e-9)
                assert np.all(ok), (name, side, s.t_s, pts[:, 2], hs)
        assert st.foot_pose(st.stance) is not None and (
            st.left_contact if st.stance == "left" else st.right_contact)
    assert n_contact > 0


@pytest.mark.parametrize("name", TERRAIN_NAMES)
def test_default_courses_hold_a_20_s_walk(name: str) -> None:
    walk = ScriptedWalk(make_terrain(name), WalkConfig(speed_mps=0.4, time_step_s=0.05,
                                                       **NO_DRIFT))
    samples = list(walk.samples(duration_s=20.0))
    assert len(samples) == 400
    assert samples[-1].true_state.base_pose[0, 3] > 7.9


def test_timing_stance_alternation_and_speed() -> None:
    cfg = WalkConfig(speed_mps=0.4, **NO_DRIFT)
    walk = ScriptedWalk(make_terrain("flat"), cfg)
    T = cfg.t_ss_s + cfg.t_ds_s
    samples = list(walk.samples(duration_s=6.0))
    assert len(samples) == 600
    for s in samples:
        k = math.floor(s.t_s / T + 1e-9)
        assert s.step_index == k
        assert s.true_state.stance == ("left" if k % 2 == 0 else "right")
        ds = s.t_s - k * T < cfg.t_ds_s - 1e-9
        assert s.true_state.left_contact and s.true_state.right_contact if ds else \
            (s.true_state.left_contact != s.true_state.right_contact)
        assert s.stamp_ns == round(s.t_s * 1e9)
    assert sum(s.touchdown for s in samples) == math.floor(samples[-1].t_s / T + 1e-9)
    # Mean forward speed over whole periods, bobbing and sway amplitudes.
    n_per = round(T * 10 / cfg.time_step_s)
    p = np.array([s.true_state.base_pose[:3, 3] for s in samples])
    v_mean = (p[n_per, 0] - p[0, 0]) / (n_per * cfg.time_step_s)
    assert v_mean == pytest.approx(0.4, rel=1e-9)
    assert p[:, 2].max() - p[:, 2].min() == pytest.approx(2 * cfg.bob_amplitude_m, rel=0.02)
    assert np.abs(p[:, 1]).max() == pytest.approx(cfg.sway_amplitude_m, rel=0.02)
    # Twist: finite-difference of positions over one sample.
    tw = np.array([s.true_state.base_twist for s in samples])
    fd = np.gradient(p, cfg.time_step_s, axis=0)
    np.testing.assert_allclose(tw[5:-5, :3], fd[5:-5], atol=2e-3)
    # Feet land a step length (v T) apart, alternating sides at stance width.
    steps = [walk.footstep(k) for k in range(1, 12)]
    xs = np.array([f.pose[0, 3] for f in steps])
    np.testing.assert_allclose(np.diff(xs), 0.4 * T, atol=1e-12)
    ys = np.array([f.pose[1, 3] for f in steps])
    np.testing.assert_allclose(np.abs(ys), 0.15, atol=1e-12)
    assert np.all(np.sign(ys[::2]) == -1) and np.all(np.sign(ys[1::2]) == 1)


def test_touchdown_jumps_drift_and_estimate_is_shifted_truth() -> None:
    cfg = WalkConfig(drift_sigma_xy_m_per_sqrt_s=0.0, drift_sigma_z_m_per_sqrt_s=0.0,
                     touchdown_jump_m=0.004)
    walk = ScriptedWalk(make_terrain("stairs", tread_m=0.5), cfg)
    for s in walk.samples(duration_s=5.0):
        np.testing.assert_allclose(s.drift_m, [0.0, 0.0, 0.004 * s.step_index], atol=1e-15)
        for name in ("base_pose", "left_foot_pose", "right_foot_pose"):
            t, e = getattr(s.true_state, name), getattr(s.estimated_state, name)
            np.testing.assert_allclose(e[:3, 3] - t[:3, 3], s.drift_m, atol=1e-12)
            np.testing.assert_array_equal(e[:3, :3], t[:3, :3])
        assert s.estimated_state.header.frame_id == "odom"
        assert s.true_state.header.frame_id == "world"


def test_random_walk_variance_matches_configuration() -> None:
    sig_xy, sig_z = 0.01, 0.004
    cfg = WalkConfig(drift_sigma_xy_m_per_sqrt_s=sig_xy, drift_sigma_z_m_per_sqrt_s=sig_z,
                     touchdown_jump_m=0.0, time_step_s=0.2)
    rng = np.random.default_rng(8)
    terrain = make_terrain("flat")
    finals = []
    for _ in range(400):
        walk = ScriptedWalk(terrain, cfg, rng=rng)
        samples = list(walk.samples(duration_s=1.0))
        assert len(samples) == 5
        finals.append(samples[-1].drift_m)
    d = np.array(finals)
    t_end = 4 * 0.2  # increments between sample 0 and sample 4
    n = len(d)
    # Sample variance of a normal: relative standard error sqrt(2 / n) ~ 7 %.
    for axis, sig in ((0, sig_xy), (1, sig_xy), (2, sig_z)):
        assert d[:, axis].var() == pytest.approx(sig**2 * t_end, rel=4 * math.sqrt(2 / n))
        assert abs(d[:, axis].mean()) < 4 * sig * math.sqrt(t_end / n)


def test_same_seed_same_samples() -> None:
    terrain = make_terrain("random", seed=2)

    def run(seed: int) -> list[bytes]:
        walk = ScriptedWalk(terrain, WalkConfig(), rng=np.random.default_rng(seed))
        return [s.estimated_state.base_pose.tobytes() + s.estimated_state.left_foot_pose.tobytes()
                for s in walk.samples(duration_s=2.0)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_sensor_poses_and_bad_input() -> None:
    m = biped_model()
    walk = ScriptedWalk(make_terrain("flat"), WalkConfig(), rng=np.random.default_rng(0))
    s = next(iter(walk.samples(duration_s=0.5, start_index=10)))
    assert s.index == 10
    T_true, T_est = sensor_poses(s, m.T_base_camera)
    np.testing.assert_allclose(T_true, s.true_state.base_pose @ m.T_base_camera)
    np.testing.assert_allclose(T_est[:3, 3] - T_true[:3, 3], s.drift_m, atol=1e-12)
    with pytest.raises(ConfigError, match="rng"):
        ScriptedWalk(make_terrain("flat"), WalkConfig())
    with pytest.raises(ConfigError):
        WalkConfig(t_ss_s=0.0)
    # A gap wider than the search range cannot be crossed.
    stones = make_terrain("stepping_stones", gap_x_m=0.9, stone_length_m=0.1, n_cols=1,
                          stone_width_m=0.5)
    walk = ScriptedWalk(stones, WalkConfig(placement_search_m=0.1, stance_width_m=0.1,
                                           **NO_DRIFT))
    with pytest.raises(TerrainError, match="no placement"):
        for _ in walk.samples(duration_s=10.0):
            pass
