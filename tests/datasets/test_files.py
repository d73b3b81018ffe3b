"""PCD / PLY folders with pose files, and elevation images."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from conftest import random_pose
from scipy.spatial.transform import Rotation

from datasets.elevation import read_elevation_image
from datasets.errors import DatasetError
from datasets.pcd import parse_stamp, read_points, read_pose_file, write_pcd, write_pose_file
from datasets.readers import ElevationImageReader, PointCloudFolderReader, open_dataset


def _folder(tmp_path: pathlib.Path, n: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    clouds = []
    for i in range(n):
        pts = rng.normal(size=(30, 3)).astype(np.float32)
        # Natural order: frame_10 after frame_9 (a plain sort would not do this).
        write_pcd(tmp_path / f"frame_{i * 5}.pcd", pts)
        clouds.append(pts)
    stamps = [1_700_000_000_123_456_789 + i * 100_000_000 for i in range(n)]
    poses = [random_pose(rng) for _ in range(n)]
    return clouds, stamps, poses


def test_pcd_folder_with_pose_file(tmp_path: pathlib.Path) -> None:
    clouds, stamps, poses = _folder(tmp_path)
    lines = ["# stamp_s x y z qw qx qy qz", ""]
    for s, T in zip(stamps, poses, strict=True):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy: x, y, z, w
        vals = [*T[:3, 3], q[3], q[0], q[1], q[2]]
        lines.append(f"{s // 10**9}.{s % 10**9:09d}, " + ", ".join(f"{v:.17g}" for v in vals))
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    frames = list(open_dataset(tmp_path))
    assert [f.source.rsplit("/", 1)[1] for f in frames] == [
        "frame_0.pcd", "frame_5.pcd", "frame_10.pcd", "frame_15.pcd"]
    for f, pts, s, T in zip(frames, clouds, stamps, poses, strict=True):
        assert f.cloud.points.tobytes() == pts.tobytes()
        assert f.stamp_ns == s  # nanoseconds survive the decimal text exactly
        assert np.allclose(f.cloud.sensor_pose, T, atol=1e-12)
        assert f.state is None and f.truth is None


def test_pose_file_round_trip_and_errors(tmp_path: pathlib.Path) -> None:
    rng = np.random.default_rng(1)
    poses = [(k * 333_333_333, random_pose(rng)) for k in range(5)]
    write_pose_file(tmp_path / "p.txt", poses)
    back = read_pose_file(tmp_path / "p.txt")
    for (s0, T0), (s1, T1) in zip(poses, back, strict=True):
        assert s0 == s1
        assert np.allclose(T0, T1, atol=1e-14)
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0 0 0 0 1 0 0 0\n0.1 0 0 0 1 0 0\n")
    with pytest.raises(DatasetError, match=r"bad\.txt: line 2: expected 8 fields"):
        read_pose_file(bad)
    bad.write_text("0.0 0 0 0 0 0 0 0\n")
    with pytest.raises(DatasetError, match=r"line 1: quaternion has zero norm"):
        read_pose_file(bad)
    bad.write_text("1.0 0 0 0 1 0 0 0\n0.5 0 0 0 1 0 0 0\n")
    with pytest.raises(DatasetError, match="line 2: stamp goes back"):
        read_pose_file(bad)
    assert parse_stamp("12") == 12 * 10**9 and parse_stamp("0.000000001") == 1
    with pytest.raises(DatasetError):
        parse_stamp("-1.0")


def test_pose_count_must_match(tmp_path: pathlib.Path) -> None:
    _folder(tmp_path, n=3)
    write_pose_file(tmp_path / "poses.txt", [(0, np.eye(4))])
    with pytest.raises(DatasetError, match="1 poses for 3 point-cloud files"):
        PointCloudFolderReader(tmp_path)


def test_without_pose_file_identity_and_period(tmp_path: pathlib.Path) -> None:
    _folder(tmp_path, n=3)
    frames = list(PointCloudFolderReader(tmp_path, frame_period_s=0.25))
    assert [f.stamp_ns for f in frames] == [0, 250_000_000, 500_000_000]
    assert all(np.array_equal(f.cloud.sensor_pose, np.eye(4)) for f in frames)


def test_organised_pcd_keeps_shape_and_nan(tmp_path: pathlib.Path) -> None:
    pts = np.arange(24, dtype=np.float32).reshape(8, 3)
    pts[2] = np.nan
    write_pcd(tmp_path / "o.pcd", pts, image_shape=(2, 4))
    got, shape = read_points(tmp_path / "o.pcd")
    assert shape == (2, 4)
    assert np.array_equal(got, pts, equal_nan=True)


def test_ply_written_by_open3d(tmp_path: pathlib.Path) -> None:
    import open3d as o3d

    pts = np.random.default_rng(2).normal(size=(50, 3)).astype(np.float32)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    assert o3d.io.write_point_cloud(str(tmp_path / "a.ply"), pc)
    (frame,) = list(open_dataset(tmp_path / "a.ply"))
    assert np.array_equal(frame.cloud.points, pts)


def test_damaged_point_cloud_files(tmp_path: pathlib.Path) -> None:
    pts = np.ones((100, 3), np.float32)
    write_pcd(tmp_path / "t.pcd", pts)
    data = (tmp_path / "t.pcd").read_bytes()
    (tmp_path / "t.pcd").write_bytes(data[:-50])
    with pytest.raises(DatasetError, match=r"t\.pcd: binary PCD truncated: .*data starts at"):
        read_points(tmp_path / "t.pcd")
    (tmp_path / "h.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n")
    with pytest.raises(DatasetError, match=r"h\.pcd: PCD header ends before its DATA line"):
        read_points(tmp_path / "h.pcd")
    (tmp_path / "n.ply").write_bytes(b"\x00\x01garbage")
    with pytest.raises(DatasetError, match=r"n\.ply: not a PLY file"):
        read_points(tmp_path / "n.ply")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no reader for this path"):
        open_dataset(tmp_path / "empty")


@pytest.mark.validation
def test_reads_real_pcd_files(validation_data: pathlib.Path) -> None:
    """Binary and ASCII PCDs written by other software, with extra fields."""
    scan, shape = read_points(validation_data / "flat_ground_scan" / "plane_noisy.pcd")
    assert scan.shape == (56423, 3) and shape is None
    patch, _ = read_points(validation_data / "plane_patch" / "sac_plane_test.pcd")
    assert patch.shape == (3283, 3)
    # First data line of the ASCII file: 1.068 0.094720997 -0.016231 ...
    assert patch[0].tolist() == pytest.approx([1.068, 0.094720997, -0.016231], abs=1e-6)


# -- elevation images -----------------------------------------------------------------


def test_png_elevation_image_layout_and_scale(tmp_path: pathlib.Path) -> None:
    import cv2

    grey = np.zeros((4, 6), np.uint8)
    grey[0, 0] = 255  # corner (+x max, +y max)
    grey[3, 5] = 51   # corner (-x max, -y max)
    alpha = np.full((4, 6), 255, np.uint8)
    alpha[1, 2] = 0
    img = np.dstack([grey, grey, grey, alpha])
    assert cv2.imwrite(str(tmp_path / "t.png"), img)
    (tmp_path / "terrain_specs.json").write_text(json.dumps(
        {"resolution_m": 0.1, "files": {"t.png": {"height_scale_m": 0.5}}}))
    frames = list(ElevationImageReader(tmp_path / "t.png", alpha_as_nan=True))
    (f,) = frames
    g = f.elevation
    assert g is not None and g.resolution_m == 0.1
    assert g.heights_m[0, 0] == pytest.approx(0.5)
    assert g.heights_m[3, 5] == pytest.approx(0.1)
    assert np.isnan(g.heights_m[1, 2])
    x, y = g.cell_centres()
    # x = Lx/2 - (row + 0.5) res with Lx = 0.4; y = Ly/2 - (col + 0.5) res with Ly = 0.6
    assert (x[0, 0], y[0, 0]) == pytest.approx((0.15, 0.25))
    assert (x[3, 5], y[3, 5]) == pytest.approx((-0.15, -0.25))
    assert f.cloud.image_shape == (4, 6)
    assert np.allclose(f.cloud.points[0], [0.15, 0.25, 0.5])
    assert np.array_equal(f.cloud.sensor_pose, np.eye(4))
    # Arguments win over the specs file.
    g2 = read_elevation_image(tmp_path / "t.png", resolution_m=0.2, height_scale_m=1.0)
    assert g2.resolution_m == 0.2 and g2.heights_m[0, 0] == pytest.approx(1.0)


def test_npy_elevation_and_errors(tmp_path: pathlib.Path) -> None:
    h = np.random.default_rng(3).uniform(0, 1, (5, 7))
    np.save(tmp_path / "h.npy", h)
    with pytest.raises(DatasetError, match="resolution unknown"):
        read_elevation_image(tmp_path / "h.npy")
    (tmp_path / "h.json").write_text('{"resolution_m": 0.05}')
    g = read_elevation_image(tmp_path / "h.npy")
    assert g.resolution_m == 0.05 and np.array_equal(g.heights_m, h)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(DatasetError, match=r"broken\.png: not a readable PNG"):
        read_elevation_image(tmp_path / "broken.png", resolution_m=0.1, height_scale_m=1.0)
    with pytest.raises(DatasetError, match="height scale unknown"):
        read_elevation_image(tmp_path / "broken.png", resolution_m=0.1)


@pytest.mark.validation
def test_shared_stairs_image(validation_data: pathlib.Path) -> None:
    """terrain_specs.json: grey 94/179/255 -> 0.221/0.421/0.600 m at 0.04 m per pixel."""
    g = read_elevation_image(validation_data / "elevation_images" /
                             "straight_stairs_1m_1m_60cm.png")
    assert g.resolution_m == 0.04 and g.heights_m.shape == (50, 50)
    levels = sorted({round(float(v), 3) for v in np.unique(g.heights_m)})
    for want in (0.221, 0.421, 0.6):
        assert any(abs(v - want) < 2e-3 for v in levels), levels


@pytest.mark.validation
def test_ocs2_terrain_image_with_explicit_scale(validation_data: pathlib.Path) -> None:
    """ocs2's step.png: 200x100 at 0.04 m; its specs file gives scale and resolution
    only as prose, so both must be passed."""
    path = validation_data / "ocs2_terrains" / "step.png"
    with pytest.raises(DatasetError, match="height scale unknown"):
        read_elevation_image(path)
    with pytest.raises(DatasetError, match="resolution unknown"):
        read_elevation_image(path, height_scale_m=0.35)
    g = read_elevation_image(path, height_scale_m=0.35, resolution_m=0.04)
    assert g.heights_m.shape == (200, 100) and g.resolution_m == 0.04
    assert 0.0 <= np.nanmin(g.heights_m) and np.nanmax(g.heights_m) <= 0.35 + 1e-12
    assert np.ptp(g.heights_m) > 0.05  # a raised step band
