"""OSC QP: fixed-base arm against analytic inverse dynamics; floating-base biped consistency."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from controller_client.osc import (
    BipedOsc,
    OscConfig,
    OscQP,
    OscReference,
    TaskGains,
    TaskTerm,
    WholeBodyModel,
)
from controller_client.robot import RobotSample
from controller_client.swing import SwingConfig, SwingTrajectory
from foothold_api.errors import ConfigError

G = 9.81
M1, M2, L1, R1, R2, I1, I2 = 2.0, 1.5, 0.5, 0.2, 0.3, 0.05, 0.03


def _arm_urdf() -> str:
    """Two links along +x at q = 0, both joints about +y, gravity -z."""
    def link(name: str, m: float, r: float, i: float) -> str:
        return (f'<link name="{name}"><inertial><origin xyz="{r} 0 0"/><mass value="{m}"/>'
                f'<inertia ixx="0.01" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="0.01"/>'
                "</inertial></link>")
    return ('<?xml version="1.0"?><robot name="arm"><link name="base"/>'
            + link("l1", M1, R1, I1) + link("l2", M2, R2, I2)
            + '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>'
              '<origin xyz="0 0 0"/><axis xyz="0 1 0"/>'
              '<limit lower="-3" upper="3" effort="100" velocity="10"/></joint>'
            + f'<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>'
              f'<origin xyz="{L1} 0 0"/><axis xyz="0 1 0"/>'
              '<limit lower="-3" upper="3" effort="100" velocity="10"/></joint></robot>')


def _analytic_tau(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Textbook planar 2R arm (Spong et al.), angles about +y so gravity acts as -cos."""
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    m11 = I1 + I2 + M1 * R1**2 + M2 * (L1**2 + R2**2 + 2 * L1 * R2 * c2)
    m12 = I2 + M2 * (R2**2 + L1 * R2 * c2)
    m22 = I2 + M2 * R2**2
    h = M2 * L1 * R2 * s2
    cor = np.array([-h * (2 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
    grav = -np.array([(M1 * R1 + M2 * L1) * G * math.cos(q[0]) + M2 * R2 * G * math.cos(q.sum()),
                      M2 * R2 * G * math.cos(q.sum())])
    return np.array([[m11, m12], [m12, m22]]) @ qdd + cor + grav


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_fixed_base_arm_matches_analytic_inverse_dynamics(solver: str) -> None:
    wbm = WholeBodyModel(_arm_urdf(), ("j1", "j2"), floating_base=False)
    qp = OscQP(wbm.nv, wbm.v_index, np.array([100.0, 100.0]), OscConfig(solver=solver),
               floating_base=False)
    rng = np.random.default_rng(5)
    for _ in range(20):
        q, qd, qdd = rng.uniform(-1.5, 1.5, 2), rng.normal(size=2), rng.normal(size=2) * 3
        wbm.set_state(q, qd)
        task = TaskTerm("joints", np.eye(2), np.zeros(2), qdd, np.full(2, 1e3))
        res = qp.solve(wbm.mass_matrix, wbm.bias, [], [task])
        assert res.status == "ok"
        np.testing.assert_allclose(res.torques, _analytic_tau(q, qd, qdd), atol=2e-3)
    # zero acceleration at rest is gravity compensation
    q = np.array([0.3, -0.7])
    wbm.set_state(q, np.zeros(2))
    res = qp.solve(wbm.mass_matrix, wbm.bias, [],
                   [TaskTerm("j", np.eye(2), np.zeros(2), np.zeros(2), np.full(2, 1e3))])
    np.testing.assert_allclose(res.torques, _analytic_tau(q, np.zeros(2), np.zeros(2)),
                               atol=1e-3)


def test_torque_limits_respected() -> None:
    wbm = WholeBodyModel(_arm_urdf(), ("j1", "j2"), floating_base=False)
    qp = OscQP(wbm.nv, wbm.v_index, np.array([3.0, 3.0]), OscConfig(), floating_base=False)
    wbm.set_state(np.zeros(2), np.zeros(2))
    res = qp.solve(wbm.mass_matrix, wbm.bias, [],
                   [TaskTerm("j", np.eye(2), np.zeros(2), np.array([50.0, 50.0]),
                             np.ones(2))])
    assert res.status == "ok"
    assert np.all(np.abs(res.torques) <= 3.0 + 1e-6)


@pytest.fixture(scope="module")
def biped() -> tuple[object, str]:
    sim_biped = pytest.importorskip("sim.biped")
    model = sim_biped.biped_model()
    return model, sim_biped.generate_urdf(model)


def _standing_sample(model: object, rng: np.random.Generator, swing_lift_m: float = 0.0
                     ) -> RobotSample:
    names = model.joint_names  # type: ignore[attr-defined]
    q = model.nominal_vector() + rng.normal(scale=0.02, size=len(names))  # type: ignore
    return RobotSample(
        time_s=0.0, base_position=np.array([0.0, 0.0, model.nominal_base_height_m]),  # type: ignore
        base_quat_wxyz=np.array([1.0, 0.01, -0.02, 0.0]),
        base_linear_velocity=rng.normal(scale=0.1, size=3),
        base_angular_velocity=rng.normal(scale=0.1, size=3),
        joint_names=names, joint_positions=q,
        joint_velocities=rng.normal(scale=0.2, size=len(names)))


@pytest.mark.parametrize("sole", [(0.0, 0.0), (0.09, 0.02)])
@pytest.mark.parametrize("double", [True, False])
def test_biped_osc_satisfies_dynamics_friction_and_limits(biped: tuple, double: bool,
                                                          sole: tuple[float, float]) -> None:
    """Residual of M qdd + h = S^T tau + Jc^T f (checked with pinocchio RNEA), cones, CoP,
    limits; DAQP and OSQP agree. Toe/heel points and the flat-sole wrench model."""
    model, urdf = biped
    rng = np.random.default_rng(11)
    osc = {s: BipedOsc(urdf, model.joint_names, model.torque_limits_nm, OscConfig(solver=s),
                       sole_half_length_m=sole[0], sole_half_width_m=sole[1])
           for s in ("daqp", "osqp")}
    for _ in range(5):
        s = _standing_sample(model, rng)
        osc["daqp"].wbm.set_from_sample(s)
        foot = osc["daqp"].wbm.frame_pose(osc["daqp"].f_foot["left"])[:3, 3]
        swing_start = osc["daqp"].wbm.frame_pose(osc["daqp"].f_foot["right"])[:3, 3]
        traj = SwingTrajectory.plan(swing_start, swing_start + [0.2, 0.0, 0.0], 0.32,
                                    SwingConfig())
        ref = OscReference("left", double, foot, 0.85, 0.05, 0.0, 0.0, 0.0, traj, 0.1, 2.0)
        res = {k: o.compute(s, ref) for k, o in osc.items()}
        for k, r in res.items():
            assert r.status == "ok", k
            w = osc[k].wbm
            tasks, contacts = osc[k].tasks_and_contacts(ref)
            # independent inverse dynamics: RNEA(q, v, qdd) = S^T tau + sum J^T f
            rnea = pin.rnea(w.model, w.data, w.q, w.v, r.qdd)
            gen = np.zeros(w.nv)
            gen[w.v_index] = r.torques
            mu = osc[k].config.friction_coefficient
            tol = 1e-4 if k == "daqp" else 2e-3  # OSQP is a first-order method (eps 1e-6, scaled)
            o = 0
            for c in contacts:
                f = r.forces[o:o + c.dim]
                o += c.dim
                gen += c.jacobian.T @ f
                rot = np.eye(3) if c.rotation is None else c.rotation
                fl = rot.T @ f[:3]
                assert fl[2] >= -tol
                assert np.all(np.abs(fl[:2]) <= mu * fl[2] + tol)
                if c.dim == 6:
                    ml = rot.T @ f[3:]
                    assert abs(ml[0]) <= sole[1] * fl[2] + tol  # CoP across the sole
                    assert abs(ml[1]) <= sole[0] * fl[2] + tol  # CoP along the sole
            assert o == len(r.forces)
            np.testing.assert_allclose(rnea, gen, atol=1e-4 * max(1.0, np.abs(rnea).max()))
            lim = np.array([model.torque_limits_nm[n] for n in model.joint_names])
            if not double:
                lim[model.joint_names.index("left_ankle_pitch")] = 5.0
            assert np.all(np.abs(r.torques) <= lim + tol)
            n_per_foot = 1 if sole[0] > 0 else 2
            assert len(contacts) == n_per_foot * (2 if double else 1)
        # Double stance leaves internal forces nearly free, so compare optimal costs, not
        # torques: the second solver must reach the same optimum.
        assert res["osqp"].cost == pytest.approx(res["daqp"].cost, rel=1e-4)
        assert res["daqp"].cost <= res["osqp"].cost + 1e-6 * abs(res["osqp"].cost)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError):
        OscConfig(solver="gurobi")
    with pytest.raises(ConfigError):
        OscConfig(friction_coefficient=0.0)


def _random_state(w: WholeBodyModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q = pin.randomConfiguration(w.model, -np.ones(w.model.nq), np.ones(w.model.nq))
    q[:3] = rng.normal(size=3)
    return q, rng.normal(size=w.nv)


def test_bias_accelerations_match_finite_differences(biped: tuple) -> None:
    """``Jdot v`` of frames and of the CoM (read after the single computeAllTerms pass of
    ``set_state``) against the central difference of their velocities along the qdd = 0
    path ``q(t) = integrate(q, v t)``, and against pinocchio's forwardKinematics(q, v, 0)."""
    model, urdf = biped
    w = WholeBodyModel(urdf, model.joint_names)
    ref = WholeBodyModel(urdf, model.joint_names)
    rng = np.random.default_rng(3)
    fids = [w.frame_id(f) for f in ("pelvis", "left_foot", "right_toe")]
    dt = 1e-6
    for _ in range(5):
        q, v = _random_state(w, rng)
        w.set_state(q, v)
        for sign, store in ((1.0, "plus"), (-1.0, "minus")):
            ref.set_state(pin.integrate(w.model, q, sign * dt * v), v)
            vel = [ref.frame_velocity(f)[:3] for f in fids] + [ref.com_velocity]
            if store == "plus":
                plus = vel
            else:
                minus = vel
        fd = [(a - b) / (2 * dt) for a, b in zip(plus, minus, strict=True)]
        got = [w.frame_jdot_v(f)[:3] for f in fids] + [w.com_jdot_v]
        for g, r in zip(got, fd, strict=True):
            np.testing.assert_allclose(g, r, atol=1e-4 * max(1.0, float(np.abs(r).max())))
        data = w.model.createData()
        pin.forwardKinematics(w.model, data, q, v, np.zeros(w.nv))
        pin.updateFramePlacements(w.model, data)
        for f in fids:
            a = pin.getFrameClassicalAcceleration(w.model, data, f,
                                                  pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            np.testing.assert_allclose(w.frame_jdot_v(f), a.vector, rtol=0, atol=1e-12)


def test_mass_matrix_is_pinocchios_crba_symmetrised(biped: tuple) -> None:
    model, urdf = biped
    w = WholeBodyModel(urdf, model.joint_names)
    rng = np.random.default_rng(4)
    q, v = _random_state(w, rng)
    w.set_state(q, v)
    m_ref = pin.crba(w.model, w.model.createData(), q)
    m_ref = np.triu(m_ref) + np.triu(m_ref, 1).T
    np.testing.assert_allclose(w.mass_matrix, m_ref, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(w.mass_matrix, w.mass_matrix.T)
    np.testing.assert_allclose(w.bias, pin.rnea(w.model, w.model.createData(), q, v,
                                                np.zeros(w.nv)), rtol=0, atol=1e-10)


def test_angular_momentum_about_a_point_against_pinocchio_and_a_body_sum(biped: tuple) -> None:
    """``angular_momentum_about`` (from ``set_state``'s centroidal momentum) equals a fresh
    ``computeCentroidalMomentum`` shifted by hand, and the sum over bodies of
    ``I_i w_i + m_i (c_i - p) x v_i`` (spatial inertias and velocities from pinocchio)."""
    model, urdf = biped
    w = WholeBodyModel(urdf, model.joint_names)
    rng = np.random.default_rng(6)
    for _ in range(3):
        q, v = _random_state(w, rng)
        w.set_state(q, v)
        p = rng.normal(scale=0.5, size=3)
        got = w.angular_momentum_about(p)
        d = w.model.createData()
        pin.computeCentroidalMomentum(w.model, d, q, v)
        c = np.asarray(d.com[0])
        ref = np.asarray(d.hg.angular) + np.cross(c - p, np.asarray(d.hg.linear))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)
        d2 = w.model.createData()
        pin.forwardKinematics(w.model, d2, q, v)
        total = np.zeros(3)
        for j in range(1, w.model.njoints):
            omf = d2.oMi[j]
            h = omf.act(w.model.inertias[j] * d2.v[j])  # body momentum in world axes at origin
            total += np.asarray(h.angular) - np.cross(p, np.asarray(h.linear))
        np.testing.assert_allclose(got, total, rtol=0, atol=1e-9)


def test_sample_in_another_joint_order_gives_the_same_state(biped: tuple) -> None:
    model, urdf = biped
    w = WholeBodyModel(urdf, model.joint_names)
    rng = np.random.default_rng(6)
    s = _standing_sample(model, rng)
    w.set_from_sample(s)
    q, v = w.q.copy(), w.v.copy()
    perm = rng.permutation(len(s.joint_names))
    names = tuple(s.joint_names[i] for i in perm)
    # the trusted constructor keeps the (already normalised) quaternion as it is
    buf = np.concatenate([s.base_position, s.base_quat_wxyz, s.base_linear_velocity,
                          s.base_angular_velocity, s.joint_positions[perm],
                          s.joint_velocities[perm]])
    s2 = RobotSample.trusted(0.0, buf, names, {}, {n: i for i, n in enumerate(names)}, False)
    w.set_from_sample(s2)
    np.testing.assert_array_equal(w.q, q)
    np.testing.assert_array_equal(w.v, v)
    # the joint angles sit where pinocchio's model says each joint is
    for i, name in enumerate(s.joint_names):
        jid = w.model.getJointId(name)
        assert w.q[w.model.joints[jid].idx_q] == s.joint_positions[i]
    w.set_from_sample(s)  # back to the first order
    np.testing.assert_array_equal(w.q, q)


@pytest.mark.parametrize("sole", [(0.0, 0.0), (0.09, 0.02)])
def test_qp_built_for_changing_contact_sets_equals_a_fresh_qp(biped: tuple,
                                                             sole: tuple[float, float]) -> None:
    """The QP keeps the constant rows of each contact set between ticks: solving through a
    sequence of single and double stances gives what a new QP gives for each tick."""
    model, urdf = biped
    rng = np.random.default_rng(8)
    osc = BipedOsc(urdf, model.joint_names, model.torque_limits_nm,
                   sole_half_length_m=sole[0], sole_half_width_m=sole[1])
    for double in (False, True, True, False, True):
        s = _standing_sample(model, rng)
        osc.wbm.set_from_sample(s)
        foot = osc.wbm.frame_pose(osc.f_foot["left"])[:3, 3]
        start = osc.wbm.frame_pose(osc.f_foot["right"])[:3, 3]
        traj = SwingTrajectory.plan(start, start + [0.2, 0.0, 0.0], 0.32, SwingConfig())
        ref = OscReference("left", double, foot, 0.85, 0.05, 0.0, 0.1, 0.0, traj, 0.1, 2.0,
                           ds_new_side="right" if double else None, ds_alpha=0.3)
        tasks, contacts = osc.tasks_and_contacts(ref)
        got = osc.solve_terms(ref, tasks, contacts)
        fresh = BipedOsc(urdf, model.joint_names, model.torque_limits_nm,
                         sole_half_length_m=sole[0], sole_half_width_m=sole[1])
        fresh.wbm.set_from_sample(s)
        want = fresh.solve_terms(ref, *fresh.tasks_and_contacts(ref))
        assert got.status == want.status == "ok"
        np.testing.assert_array_equal(got.torques, want.torques)
        np.testing.assert_array_equal(got.forces, want.forces)
        assert got.cost == want.cost


def test_one_axis_accel_is_the_array_formula() -> None:
    rng = np.random.default_rng(9)
    for _ in range(50):
        kp, kd, e, de = rng.normal(size=4) * 100
        g = TaskGains((1.0,), (abs(kp),), (abs(kd),))
        np.testing.assert_array_equal(g.accel1(e, de), g.accel(np.array([e]), np.array([de])))


def test_accel_from_floats_is_the_array_formula() -> None:
    rng = np.random.default_rng(10)
    for n in (2, 3):
        for _ in range(50):
            kp, kd = tuple(np.abs(rng.normal(size=n)) * 300), tuple(np.abs(rng.normal(size=n)) * 30)
            g = TaskGains((1.0,) * n, kp, kd)
            e, de, ff = rng.normal(size=(3, n)) * 10
            np.testing.assert_array_equal(g.accel_seq(e.tolist(), de.tolist()), g.accel(e, de))
            np.testing.assert_array_equal(g.accel_seq(e.tolist(), de.tolist(), ff.tolist()),
                                          g.accel(e, de, ff))
    with pytest.raises(ValueError):
        TaskGains((1.0, 1.0), (1.0, 1.0), (1.0, 1.0)).accel_seq([1.0], [1.0, 2.0])


def test_knee_floor_task_only_below_the_floor(biped: tuple) -> None:
    """``OscReference.knee_floor_rad``: a knee straighter than the floor gets a joint task
    ``Kp (floor - q) - Kd qd`` (the gains of ``OscConfig.knee_floor``) and the QP flexes it;
    a knee above the floor, or no floor, adds no task."""
    model, urdf = biped
    rng = np.random.default_rng(5)
    osc = BipedOsc(urdf, model.joint_names, model.torque_limits_nm)
    s = _standing_sample(model, rng)
    names = list(model.joint_names)
    q = np.array(s.joint_positions, dtype=float)
    v = np.zeros(len(names))
    q[names.index("left_knee")] = 0.05  # nearly straight stance leg
    v[names.index("left_knee")] = -0.3  # and still straightening
    s = RobotSample(time_s=0.0, base_position=s.base_position, base_quat_wxyz=s.base_quat_wxyz,
                    base_linear_velocity=s.base_linear_velocity,
                    base_angular_velocity=s.base_angular_velocity, joint_names=tuple(names),
                    joint_positions=q, joint_velocities=v)
    osc.wbm.set_from_sample(s)
    foot = osc.wbm.frame_pose(osc.f_foot["left"])[:3, 3]
    g = osc.config.knee_floor
    for floor, expect in ((None, []), (0.25, ["left_knee"]), (0.02, [])):
        ref = OscReference("left", False, foot, 0.85, knee_floor_rad=floor)
        tasks, contacts = osc.tasks_and_contacts(ref)
        knee = [t for t in tasks if t.name.endswith("_knee")]
        assert [t.name for t in knee] == expect
        if expect:
            assert knee[0].accel[0] == pytest.approx(g.kp[0] * (0.25 - 0.05) + g.kd[0] * 0.3)
            i = osc.wbm.v_index[names.index("left_knee")]
            assert knee[0].jacobian[0, i] == 1.0 and np.count_nonzero(knee[0].jacobian) == 1
            res = osc.solve_terms(ref, tasks, contacts)
            base = osc.solve_terms(OscReference("left", False, foot, 0.85),
                                   *osc.tasks_and_contacts(OscReference("left", False, foot,
                                                                        0.85)))
            assert res.status == "ok" and res.qdd[i] > base.qdd[i]
