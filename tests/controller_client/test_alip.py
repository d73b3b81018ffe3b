"""ALIP model pieces against numerical integration (scipy solve_ivp) and scipy expm."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from controller_client.alip import AlipModel, SagittalResidual, stance_sign
from foothold_api.errors import ConfigError

M, H, G = 33.0, 0.85, 9.81
ALIP = AlipModel(mass_kg=M, com_height_m=H, gravity_mps2=G)
IVP = {"method": "DOP853", "rtol": 1e-13, "atol": 1e-13}


def physical_rhs(x: np.ndarray, contact_xy: np.ndarray, u: float) -> np.ndarray:
    """ALIP about a contact point written out by hand (not from the module).

    ``x`` is the CoM position relative to the stance foot and the angular
    momentum; the contact (CoP) sits at ``contact_xy`` relative to that foot.
    """
    rx, ry = x[0] - contact_xy[0], x[1] - contact_xy[1]
    return np.array([x[3] / (M * H), -x[2] / (M * H), -M * G * ry, M * G * rx + u])


def integrate(x0: np.ndarray, t: float, contact, u: float = 0.0) -> np.ndarray:
    sol = solve_ivp(lambda s, x: physical_rhs(x, contact(s), u), (0.0, t), x0, **IVP)
    assert sol.success
    return sol.y[:, -1]


def random_state(rng: np.random.Generator) -> np.ndarray:
    return rng.normal(0, 1, 4) * np.array([0.1, 0.1, 5.0, 5.0])


def test_matrix_is_paper_eq1_and_expm_is_exact() -> None:
    A = ALIP.A
    assert A[0, 3] == pytest.approx(1 / (M * H)) and A[1, 2] == pytest.approx(-1 / (M * H))
    assert A[2, 1] == pytest.approx(-M * G) and A[3, 0] == pytest.approx(M * G)
    np.testing.assert_allclose(A @ A, ALIP.omega**2 * np.eye(4), rtol=1e-12, atol=1e-9)
    for t in (0.0, 0.013, 0.1, 0.32, 0.42):
        ref = scipy.linalg.expm(A * t)
        np.testing.assert_allclose(ALIP.expm(t), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    ts = np.array([0.01, 0.2])
    np.testing.assert_allclose(ALIP.expm(ts)[1], scipy.linalg.expm(A * 0.2), rtol=1e-12)


def test_discretisation_matches_solve_ivp_with_held_torque() -> None:
    rng = np.random.default_rng(0)
    for dt in (0.01, 0.035, 0.32):
        Ad, Bd = ALIP.discretize(dt)
        for _ in range(3):
            x0, u = random_state(rng), float(rng.uniform(-5, 5))
            ref = integrate(x0, dt, lambda s: np.zeros(2), u)
            np.testing.assert_allclose(Ad @ x0 + Bd[:, 0] * u, ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("hold", ["foh", "zoh"])
def test_reset_map_matches_integrated_double_stance(hold: str) -> None:
    """Integrate double stance with the CoP moving (FOH) or jumped (ZOH), then re-origin."""
    rng = np.random.default_rng(1)
    t_ds = 0.1
    reset = ALIP.reset_map(t_ds, hold)
    for _ in range(5):
        x_minus = random_state(rng)
        step = np.array([rng.uniform(-0.1, 0.5), rng.uniform(-0.4, 0.4), rng.uniform(-0.1, 0.1)])
        if hold == "foh":
            def cop(s: float, st: np.ndarray = step) -> np.ndarray:
                return s / t_ds * st[:2]
        else:
            def cop(s: float, st: np.ndarray = step) -> np.ndarray:
                return st[:2]
        x_end = integrate(x_minus, t_ds, cop)
        # CoM relative to the new stance foot: subtract the step.
        expected = x_end - np.array([step[0], step[1], 0.0, 0.0])
        np.testing.assert_allclose(reset.apply(x_minus, step), expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(reset.A_r @ x_minus + reset.B_ds @ step, x_end, atol=1e-9)
    np.testing.assert_array_equal(reset.B_r[:, 2], 0.0)
    np.testing.assert_allclose(reset.B_r, reset.B_ds - reset.B_fp)


def test_step_to_step_matches_single_stance_plus_reset() -> None:
    rng = np.random.default_rng(2)
    t_ss, t_ds = 0.32, 0.10
    A_s, B_s = ALIP.step_to_step(t_ss, t_ds)
    np.testing.assert_allclose(A_s, scipy.linalg.expm(ALIP.A * (t_ss + t_ds)), rtol=1e-11)
    for _ in range(3):
        x1 = random_state(rng)
        step = rng.uniform(-0.4, 0.4, 2)
        x_minus = integrate(x1, t_ss, lambda s: np.zeros(2))
        x_end = integrate(x_minus, t_ds, lambda s, st=step: s / t_ds * st)
        expected = x_end - np.array([step[0], step[1], 0.0, 0.0])
        np.testing.assert_allclose(A_s @ x1 + B_s @ step, expected, atol=1e-9)


@pytest.mark.parametrize("v", [(0.0, 0.0), (0.4, 0.0), (0.2, -0.15)])
def test_reference_orbit_is_period_two(v: tuple[float, float]) -> None:
    t_ss, t_ds, w = 0.32, 0.10, 0.3
    orb = ALIP.reference_orbit(v, w, t_ss, t_ds)
    T = t_ss + t_ds
    # Footstep sequence of eq. (vdes): sigma = -1 in left stance.
    np.testing.assert_allclose(orb.step("left"), [v[0] * T, -w + v[1] * T, 0.0])
    np.testing.assert_allclose(orb.step("right"), [v[0] * T, w + v[1] * T, 0.0])
    # Roll the orbit out with the integrator: left -> right -> left returns to the start.
    x = orb.start_state("left")
    for side in ("left", "right"):
        step = orb.step(side)[:2]
        x_minus = integrate(x, t_ss, lambda s: np.zeros(2))
        x = integrate(x_minus, t_ds, lambda s, st=step: s / t_ds * st) - np.r_[step, 0, 0]
        other = "right" if side == "left" else "left"
        np.testing.assert_allclose(x, orb.start_state(other), atol=1e-9)
    # Symmetry of the period-2 orbit at zero lateral velocity.
    if v[1] == 0.0:
        xl, xr = orb.x_left, orb.x_right
        np.testing.assert_allclose([xl[0], xl[3]], [xr[0], xr[3]], atol=1e-12)
        np.testing.assert_allclose([xl[1], xl[2]], [-xr[1], -xr[2]], atol=1e-12)


def test_stance_sign_and_validation() -> None:
    assert stance_sign("left") == -1.0 and stance_sign("right") == 1.0
    with pytest.raises(ValueError, match="stance_side"):
        stance_sign("middle")
    with pytest.raises(ConfigError):
        AlipModel(mass_kg=-1.0)
    with pytest.raises(ValueError):
        ALIP.discretize(float("nan"))
    with pytest.raises(ValueError):
        ALIP.reference_orbit((np.nan, 0.0), 0.3, 0.32, 0.1)
    with pytest.raises(ConfigError):
        ALIP.reset_map(0.1, hold="soh")  # type: ignore[arg-type]


def _sagittal_alip_with_moment(x0: float, l0: float, d: float, t: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Closed form of ``dx/dt = L / (m H)``, ``dL/dt = m g x + d`` (sagittal ALIP, constant
    extra moment ``d``, no ankle torque): written out here, not taken from the module."""
    w = np.sqrt(G / H)
    xs = -d / (M * G)  # the equilibrium the constant moment shifts
    x = xs + (x0 - xs) * np.cosh(w * t) + l0 / (M * H * w) * np.sinh(w * t)
    lam = M * H * w * (x0 - xs) * np.sinh(w * t) + l0 * np.cosh(w * t)
    return x, lam


@pytest.mark.parametrize("d", [6.4, -3.0, 0.0])
def test_sagittal_residual_recovers_a_constant_moment(d: float) -> None:
    """Exact ALIP motion with an extra constant moment ``d``: every tick's residual is ``d`` to
    O(dt^2), the profile converges to it over stances, and the remaining impulse is the sum of
    the rest of the stance's ticks; a planned ankle torque is not counted as residual."""
    dt, n = 1e-3, 320
    t = np.arange(n) * dt
    x, lam = _sagittal_alip_with_moment(-0.12, 22.0, d, t)
    res = SagittalResidual(M, G, dt, 2 * n, alpha=0.5)
    for _ in range(12):
        res.break_sequence()
        for k in range(n):
            res.update(k, float(x[k]), float(lam[k]), 0.0)
    prof = res.profile
    assert prof[0] == 0.0 and np.all(prof[n:] == 0.0)  # no interval before tick 0 / past n
    np.testing.assert_allclose(prof[1:n], d, atol=2e-3)
    assert res.remaining_impulse(100) == pytest.approx(d * (n - 101) * dt, abs=1e-3)
    # The stance mean over ticks 1..n-1 is d; ticks past the stance (never measured) count 0.
    assert res.mean_moment(n - 1) == pytest.approx(d, abs=2e-3)
    assert res.mean_moment(2 * (n - 1)) == pytest.approx(d / 2, abs=2e-3)
    with pytest.raises(ValueError):
        res.mean_moment(0)
    # The same motion produced by an ankle torque u = d (the MPFC's plan): no residual.
    res_u = SagittalResidual(M, G, dt, n, alpha=1.0)
    for k in range(n):
        res_u.update(k, float(x[k]), float(lam[k]), d)
    np.testing.assert_allclose(res_u.profile[1:], 0.0, atol=2e-3)


def test_sagittal_residual_skips_gaps_and_rejects_bad_input() -> None:
    res = SagittalResidual(M, G, 1e-3, 10, alpha=1.0)
    res.update(1, 0.0, 0.0, 0.0)
    res.update(3, 0.0, 5.0, 0.0)  # tick 2 missing: no residual from this pair
    assert np.all(res.profile == 0.0)
    res.update(4, 0.0, 6.0, 0.0)  # (6 - 5) / 1 ms
    assert res.profile[4] == pytest.approx(1000.0)
    res.break_sequence()
    res.update(5, 0.0, 0.0, 0.0)
    assert res.profile[5] == 0.0
    with pytest.raises(ValueError):
        res.update(6, float("nan"), 0.0, 0.0)
    for bad in (dict(alpha=0.0), dict(alpha=1.5), dict(n_ticks=0), dict(dt_s=0.0)):
        kw = dict(mass_kg=M, gravity_mps2=G, dt_s=1e-3, n_ticks=10, alpha=0.2) | bad
        with pytest.raises(ConfigError):
            SagittalResidual(**kw)  # type: ignore[arg-type]
