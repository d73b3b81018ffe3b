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
