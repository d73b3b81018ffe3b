"""The biped model and the PyBullet world against independent references."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as pb
import pytest

from foothold_api.errors import ConfigError
from sim.biped import JOINT_NAMES, BipedSpec, biped_model, generate_urdf, write_urdf
from sim.terrain import Box, Ramp, Terrain, make_terrain
from sim.world import World, WorldConfig, pose_from_matrix, pose_matrix


@pytest.fixture()
def cache(tmp_path):
    return str(tmp_path)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    T = pose_matrix(rng.uniform(-1, 1, 3), q / np.linalg.norm(q))
    return T


def test_urdf_names_masses_and_limits(cache) -> None:
    m = biped_model()
    root = ET.fromstring(generate_urdf(m))
    masses = [float(link.find("inertial/mass").get("value")) for link in root.findall("link")]
    assert sum(masses) == pytest.approx(32.0, abs=0.01)
    joints = {j.get("name"): j for j in root.findall("joint")}
    revolute = [n for n, j in joints.items() if j.get("type") == "revolute"]
    assert tuple(revolute) == JOINT_NAMES
    assert JOINT_NAMES == tuple(f"{s}_{j}" for s in ("left", "right") for j in
                                ("hip_roll", "hip_yaw", "hip_pitch", "knee", "ankle_pitch"))
    for n in revolute:
        lim = joints[n].find("limit")
        assert float(lim.get("lower")) < float(lim.get("upper"))
        assert float(lim.get("effort")) > 0
    # Right hip roll/yaw limits mirror the left ones.
    assert m.joint_limits_rad["right_hip_roll"] == (-m.joint_limits_rad["left_hip_roll"][1],
                                                    -m.joint_limits_rad["left_hip_roll"][0])
    links = {link.get("name") for link in root.findall("link")}
    for s in ("left", "right"):
        assert {f"{s}_toe", f"{s}_heel", f"{s}_foot", f"{s}_foot_link"} <= links
    assert "camera" in links and "pelvis" in links


def test_pybullet_mass_com_and_frames_match_model_kinematics(cache) -> None:
    m = biped_model()
    rng = np.random.default_rng(0)
    with World(make_terrain("flat"), WorldConfig(gravity_mps2=0.0)) as w:
        robot = w.add_biped(m, cache_dir=cache)
        assert robot.total_mass_kg == pytest.approx(m.total_mass_kg, rel=1e-12)
        assert 31.0 < robot.total_mass_kg < 33.0
        for _ in range(5):
            lo = np.array([m.joint_limits_rad[j][0] for j in JOINT_NAMES])
            hi = np.array([m.joint_limits_rad[j][1] for j in JOINT_NAMES])
            q = rng.uniform(lo, hi)
            T_base = _random_pose(rng)
            robot.reset(T_base, q)
            np.testing.assert_allclose(robot.base_pose(), T_base, atol=1e-9)
            np.testing.assert_allclose(robot.joint_state()[0], q, atol=1e-12)
            frames = m.frame_poses(q, T_base)
            for name in robot.link_names:
                np.testing.assert_allclose(robot.link_pose(name), frames[name], atol=1e-6,
                                           err_msg=name)
            np.testing.assert_allclose(robot.com_position(), m.com_position(q, T_base),
                                       atol=1e-6)
        # Nominal crouch: CoM 0.85 m above flat soles, as the model says.
        T0 = robot.stand_at((0.0, 0.0))
        toe, heel, foot = (robot.link_pose(f"left_{k}") for k in ("toe", "heel", "foot"))
        # PyBullet's link states carry single-precision rounding (~1e-8 m).
        assert np.linalg.norm(toe[:3, 3] - heel[:3, 3]) == pytest.approx(0.18, abs=1e-6)
        np.testing.assert_allclose(foot[:3, 3], 0.5 * (toe[:3, 3] + heel[:3, 3]), atol=1e-6)
        np.testing.assert_allclose(foot[:3, :3], np.eye(3), atol=1e-6)  # flat, x forward
        assert foot[2, 3] == pytest.approx(0.0, abs=1e-6)
        assert robot.com_position()[2] - foot[2, 3] == pytest.approx(0.85, abs=1e-6)
        # The foot frames (ALIP contact points) sit under the CoM, within 5 mm along x.
        assert abs(robot.com_position()[0] - foot[0, 3]) < 5e-3
        assert T0[2, 3] == pytest.approx(m.nominal_base_height_m, abs=1e-9)
        # Camera: on the pelvis, looking ahead and 30-45 degrees down.
        cam = robot.link_pose("camera")
        pitch = math.degrees(math.asin(-cam[2, 0]))
        assert 30.0 <= pitch <= 45.0
        np.testing.assert_allclose(cam, T0 @ m.T_base_camera, atol=1e-6)


def test_pinocchio_agrees_on_mass_and_com(capfd) -> None:
    pin = pytest.importorskip("pinocchio")
    m = biped_model()
    model = pin.buildModelFromXML(generate_urdf(m), pin.JointModelFreeFlyer())
    # Standard URDF only: urdfdom reports no element it cannot parse.
    assert "Error" not in capfd.readouterr().err
    data = model.createData()
    q = pin.neutral(model)
    # Pinocchio orders joints by the URDF tree (same as JOINT_NAMES here).
    names = [model.names[i] for i in range(2, model.njoints)]
    assert tuple(names) == JOINT_NAMES
    qn = m.nominal_vector()
    q[7:] = qn
    com = pin.centerOfMass(model, data, q)
    np.testing.assert_allclose(com, m.com_position(qn), atol=1e-9)
    assert pin.computeTotalMass(model) == pytest.approx(m.total_mass_kg, rel=1e-12)


def test_write_urdf_caches_by_content(tmp_path) -> None:
    a = write_urdf(cache_dir=tmp_path)
    assert write_urdf(cache_dir=tmp_path) == a
    b = write_urdf(biped_model(BipedSpec(camera_pitch_deg=40.0)), cache_dir=tmp_path)
    assert a != b and a.read_text() != b.read_text()
    assert a.read_text() == generate_urdf()


def test_spec_validation() -> None:
    with pytest.raises(ConfigError):
        BipedSpec(thigh_mass_kg=-1.0)
    with pytest.raises(ConfigError):
        BipedSpec(knee_limit_rad=(1.0, 0.5))
    with pytest.raises(ConfigError, match="out of reach"):
        biped_model(BipedSpec(nominal_com_height_m=2.0))


def test_loaded_without_damping_and_velocity_motors(cache) -> None:
    with World(make_terrain("flat"), WorldConfig(gravity_mps2=0.0)) as w:
        robot = w.add_biped(cache_dir=cache)
        robot.reset(np.eye(4) @ pose_matrix([0, 0, 3.0], [0, 0, 0, 1]), None,
                    joint_velocities={"left_knee": 1.0})
        # With no gravity, no damping and the velocity motors off, a spinning knee coasts.
        for _ in range(100):
            w.step()
        qd = robot.joint_state()[1]
        assert abs(qd[JOINT_NAMES.index("left_knee")]) > 0.5
        for i in range(-1, pb.getNumJoints(robot.body_id, physicsClientId=w.client)):
            info = pb.getDynamicsInfo(robot.body_id, i, physicsClientId=w.client)
            assert info[1] == pytest.approx(1.0)  # lateral friction from WorldConfig
        applied = robot.set_torques({"left_knee": 1e6, "right_ankle_pitch": -1e6})
        assert applied[JOINT_NAMES.index("left_knee")] == pytest.approx(195.0)
        assert applied[JOINT_NAMES.index("right_ankle_pitch")] == pytest.approx(-45.0)
        with pytest.raises(ConfigError, match="unknown joint"):
            robot.joint_index("left_ankle_roll")
        with pytest.raises(ConfigError, match="unknown joints"):
            robot.set_torques({"left_ankle_roll": 1.0})
        with pytest.raises(ConfigError):
            w.step(-1)


def test_base_twist_round_trip(cache) -> None:
    with World(make_terrain("flat"), WorldConfig(gravity_mps2=0.0)) as w:
        robot = w.add_biped(cache_dir=cache)
        rng = np.random.default_rng(2)
        T = _random_pose(rng)
        tw = rng.standard_normal(6)
        robot.reset(T, robot.model.nominal_vector(), base_twist=tw)
        np.testing.assert_allclose(robot.base_twist(), tw, atol=1e-9)
        # The pelvis origin moves with the commanded linear velocity.
        w.step(1)
        # Position after one step: semi-implicit Euler of a free rigid body.
        moved = robot.base_pose()[:3, 3] - T[:3, 3]
        np.testing.assert_allclose(moved / w.time_step_s, tw[:3], atol=0.05)


def test_pose_conversions_round_trip() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        T = _random_pose(rng)
        pos, q = pose_from_matrix(T)
        np.testing.assert_allclose(pose_matrix(pos, q), T, atol=1e-12)
        # Against PyBullet's own conversion.
        R = np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)


def test_world_geometry_matches_terrain_by_ray_tests() -> None:
    prims = [
        Box(center_xy=(0.0, 0.0), size_xy=(1.0, 0.8), yaw_rad=0.3, z_top_m=0.1, z_bottom_m=-0.3),
        Ramp(center_xy=(1.5, 0.0), size_xy=(1.2, 0.6), yaw_rad=-0.5, z_start_m=0.05,
             z_end_m=0.4, z_bottom_m=-0.3),
        Box(center_xy=(0.2, 1.3), size_xy=(0.5, 0.5), z_top_m=0.25, z_bottom_m=-0.3),
    ]
    terrain = Terrain(prims, ground_height_m=-0.1)
    rng = np.random.default_rng(3)
    xy = rng.uniform([-1, -1], [2.5, 2], size=(2000, 2))
    with World(terrain) as w:
        assert len(w.terrain_body_ids) == 3 and w.ground_body_id is not None
        starts = np.column_stack([xy, np.full(len(xy), 2.0)])
        ends = np.column_stack([xy, np.full(len(xy), -2.0)])
        hits = pb.rayTestBatch(starts.tolist(), ends.tolist(), physicsClientId=w.client)
    z = np.array([h[3][2] if h[0] >= 0 else np.nan for h in hits])
    # Bullet's box ray test accepts hits a fraction of a millimetre outside an edge:
    # skip rays within 1 mm of any footprint edge.
    near_edge = np.zeros(len(xy), dtype=bool)
    for p in prims:
        loc = p.to_local(xy)
        d = np.maximum(np.abs(loc[:, 0]) - p.size_xy[0] / 2, np.abs(loc[:, 1]) - p.size_xy[1] / 2)
        near_edge |= np.abs(d) < 1e-3
    assert near_edge.mean() < 0.02
    np.testing.assert_allclose(z[~near_edge], terrain.height(xy[~near_edge]), atol=1e-6)


def test_standing_under_joint_pd_does_not_fall(cache) -> None:
    with World(make_terrain("flat")) as w:
        robot = w.add_biped(cache_dir=cache)
        T0 = robot.stand_at((0.0, 0.0), clearance_m=0.002)
        qn = robot.model.nominal_vector()
        kp = np.array([400.0, 400.0, 600.0, 600.0, 200.0] * 2)
        kd = np.array([10.0, 10.0, 15.0, 15.0, 5.0] * 2)
        for _ in range(2000):  # 2 s
            robot.set_torques(robot.pd_torques(qn, kp, kd))
            w.step()
        T = robot.base_pose()
        assert w.time_s == pytest.approx(2.0)
        assert abs(T[2, 3] - T0[2, 3]) < 0.03
        tilt = math.degrees(math.acos(min(1.0, T[2, 2])))
        assert tilt < 5.0
        assert robot.foot_in_contact("left") and robot.foot_in_contact("right")
        total = robot.foot_contact_force("left") + robot.foot_contact_force("right")
        assert total == pytest.approx(robot.total_mass_kg * 9.81, rel=0.03)
        assert np.linalg.norm(robot.base_twist()[:3]) < 0.1
