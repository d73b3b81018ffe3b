"""The torch map against the benchmark's independent NumPy implementation of the same update,
over a walk with recentring, visibility clearing, outliers and re-seeding."""

from __future__ import annotations

import numpy as np

from benchmarks.bench_elevation import NumpyElevationMap, synthetic_frames
from foothold_api.messages import Header, PointCloudFrame, RobotState
from mapping_service.elevation import ElevationMap, ElevationMapConfig


def robot(x: float) -> RobotState:
    base = np.eye(4)
    base[0, 3] = x
    far = np.eye(4)
    far[0, 3] = x - 10.0
    return RobotState(Header(), base, np.zeros(6), far, far)


def test_torch_map_equals_numpy_anchor_over_a_walk():
    rng = np.random.default_rng(3)
    frames = synthetic_frames(15_000, 3, rng)
    cfg = ElevationMapConfig(dtype="float64", visibility_rays=512)
    m = ElevationMap(cfg)
    ref = NumpyElevationMap(cfg)
    t = 0.0
    n_vis = 0
    for k in range(12):
        x = 0.06 * k  # the grid recentres by two to three cells per frame
        base = frames[k % 3]
        pose = base.sensor_pose.copy()
        pose[0, 3] = x
        fr = PointCloudFrame(Header(), base.points, pose, image_shape=base.image_shape)
        st = m.update(fr, robot(x), t)
        ref.update(fr, robot(x), t)
        n_vis += st.n_visibility_cells
        t += 1.0 / 30.0
    assert st.n_reseeded_cells > 0 and st.n_fused_cells > 1000 and n_vis > 0
    s = m.snapshot()
    assert m.origin_index == ref.origin
    ref_valid = np.isfinite(ref.p)
    np.testing.assert_array_equal(s.valid, ref_valid)
    np.testing.assert_allclose(s.height_m[s.valid], ref.h[ref_valid], rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.variance_m2[s.valid], ref.p[ref_valid], rtol=1e-9)
    np.testing.assert_array_equal(s.point_count[s.valid], ref.count[ref_valid])
