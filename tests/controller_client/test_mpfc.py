"""MPFC: formulation, exact branch-and-bound, typed results.

Independent references: brute-force enumeration of every foothold
assignment (each QP solved with every big-M row), the paper's cost and
dynamics re-evaluated from the returned trajectory, the reference gait of
the ALIP orbit on flat ground, and Gurobi / cvxpy on the uncondensed model
in ``test_mpfc_backends.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely.geometry

from controller_client.mpfc import (
    MPFC,
    MPFCParams,
    MPFCProblem,
    MPFCSolution,
    MPFCStatus,
    condense,
    rot_z,
    select_footholds,
    tail_structure,
)
from controller_client.mpfc_backends import Instance, random_instance, solve_brute_force
from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold

PARAMS = MPFCParams()


def square(cx: float, cy: float, half: float, z: float = 0.0, fid: int = 0) -> ConvexFoothold:
    xy = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half + [cx, cy]
    return ConvexFoothold.from_polygon(xy, normal=(0, 0, 1), offset=z, foothold_id=fid)


def solve(mpfc: MPFC, inst: Instance) -> MPFCSolution:
    return mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds, inst.v_des,
                      inst.t_remaining_s, yaw_rad=inst.yaw_rad)


def paper_cost(sol: MPFCSolution) -> float:
    """Eq. (mpc_cost) evaluated directly from the returned plan."""
    prob = sol.problem
    assert prob is not None
    par = prob.params
    err = sol.states - prob.x_ref
    K = prob.K
    run = np.einsum("nki,ij,nkj->", err[:, : K - 1], prob.Q, err[:, : K - 1])
    term = err[-1, -1] @ prob.Qf @ err[-1, -1]
    return float(run + term + par.r_weight * np.sum(sol.ankle_torques_nm**2)
                 + par.com_box_slack_weight * sol.com_slack_m**2)


def check_plan(sol: MPFCSolution, inst: Instance) -> None:
    """Dynamics, resets, limits, no crossing and foothold containment of a plan."""
    prob = sol.problem
    assert prob is not None
    par = prob.params
    X, U, P = sol.states, sol.ankle_torques_nm, sol.footsteps_stance
    np.testing.assert_allclose(X[0, 0], inst.x0, atol=1e-12)
    prev = np.zeros(3)
    for n in range(prob.N):
        for k in range(prob.K - 1):
            np.testing.assert_allclose(X[n, k + 1], prob.Ad[n] @ X[n, k] + prob.Bd[n] * U[n, k],
                                       atol=1e-8)
        if n < prob.N - 1:
            step = P[n] - prev
            np.testing.assert_allclose(X[n + 1, 0], prob.A_r @ X[n, -1] + prob.B_r @ step[:2],
                                       atol=1e-8)
            lateral = step[1]
            if prob.sides[n] == "left":
                assert lateral <= -par.no_crossing_margin_m + 1e-7
            else:
                assert lateral >= par.no_crossing_margin_m - 1e-7
            prev = P[n]
    assert np.all(np.abs(U) <= par.ankle_torque_limit_nm + 1e-7)
    com = np.abs(X[:, :, :2]).reshape(-1, 2)[1:]
    assert np.all(com[:, 0] <= par.com_x_limit_m + sol.com_slack_m + 1e-7)
    assert np.all(com[:, 1] <= par.com_y_limit_m + sol.com_slack_m + 1e-7)
    for j, idx in enumerate(sol.chosen_foothold_indices):
        fh = inst.footholds[idx]
        p = sol.footsteps_world[j]
        viol = float(np.max(fh.A @ p[:2] - fh.c))
        assert viol <= 1e-7, f"step {j} leaves foothold {idx} by {viol} m"
        assert abs(fh.normal @ p - fh.offset) <= 1e-7
        assert fh.foothold_id == sol.chosen_foothold_ids[j]


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("t_rem", [0.32, 0.17, 0.0])
def test_flat_ground_gives_reference_gait(side: str, t_rem: float) -> None:
    mpfc = MPFC(PARAMS)
    v = np.array([0.35, 0.05])
    yaw = 0.7
    foot = np.array([1.0, -2.0, 0.3])
    ground = ConvexFoothold.from_polygon(
        np.array([[-3, -3], [3, -3], [3, 3], [-3, 3]]) + foot[:2], normal=(0, 0, 1),
        offset=0.3, foothold_id=9)
    x0 = mpfc.reference_state(side, v, t_rem)
    sol = mpfc.solve(x0, foot, side, [ground], v, t_rem, yaw_rad=yaw)
    assert sol.status is MPFCStatus.OPTIMAL and bool(sol)
    orb = mpfc.alip.reference_orbit(v, PARAMS.stance_width_m, PARAMS.t_ss_s, PARAMS.t_ds_s)
    other = "right" if side == "left" else "left"
    expected = np.array([orb.step(side), orb.step(side) + orb.step(other)])
    np.testing.assert_allclose(sol.footsteps_stance, expected, atol=1e-7)
    np.testing.assert_allclose(sol.footsteps_world, foot + expected @ rot_z(yaw).T, atol=1e-7)
    np.testing.assert_allclose(sol.ankle_torques_nm, 0.0, atol=1e-6)
    assert sol.cost == pytest.approx(0.0, abs=1e-8)
    assert sol.chosen_foothold_ids == (9, 9)
    assert sol.qp_count == 1


def random_instances(n_footholds: int, count: int, seed: int) -> list[Instance]:
    rng = np.random.default_rng([seed, n_footholds])
    mpfc = MPFC(PARAMS)
    return [random_instance(rng, mpfc, n_footholds) for _ in range(count)]


def _problem(mpfc: MPFC, inst: Instance, **kw: object) -> MPFCProblem:
    """``mpfc.build_problem`` for a random instance (``kw``: e.g. a disturbance)."""
    return mpfc.build_problem(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                              inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad,
                              **kw)  # type: ignore[arg-type]


def solve_like_brute_force(mpfc: MPFC, inst: Instance) -> tuple[MPFCSolution, bool]:
    """Solve ``inst``; check feasibility against brute-force enumeration and, when feasible,
    the optimal status, the cost (1e-7 relative), the paper's cost and the plan."""
    sol = solve(mpfc, inst)
    assert sol.problem is not None
    ref = solve_brute_force(sol.problem)
    assert bool(sol) == ref.feasible, sol.reason
    if ref.feasible:
        assert sol.status is MPFCStatus.OPTIMAL
        assert abs(sol.cost - ref.cost) <= 1e-7 * max(1.0, abs(ref.cost))
        assert paper_cost(sol) == pytest.approx(sol.cost, rel=1e-8, abs=1e-8)
        check_plan(sol, inst)
    return sol, ref.feasible


@pytest.mark.parametrize("n_footholds", [1, 3, 5, 10])
def test_optimal_against_brute_force(n_footholds: int) -> None:
    """>= 200 seeded terrains per count: same optimum as enumerating every assignment."""
    mpfc = MPFC(PARAMS)
    n_feasible = 0
    for inst in random_instances(n_footholds, 200, seed=11):
        mpfc.reset()
        sol, feasible = solve_like_brute_force(mpfc, inst)
        if not feasible:
            assert sol.status is MPFCStatus.INFEASIBLE
            continue
        n_feasible += 1
        assert sol.lower_bound <= sol.cost + 1e-9 * max(1.0, abs(sol.cost))
    assert n_feasible >= 150


def test_warm_start_reuses_previous_assignment() -> None:
    """Re-solving with the previous assignment as incumbent: same optimum, fewer QPs overall."""
    mpfc = MPFC(PARAMS)
    cold_total = warm_total = 0
    for inst in random_instances(10, 60, seed=5):
        mpfc.reset()
        first = solve(mpfc, inst)
        if not first or first.qp_count < 2:
            continue
        again = solve(mpfc, inst)
        assert again.cost == pytest.approx(first.cost, rel=1e-9, abs=1e-9)
        assert again.chosen_foothold_ids == first.chosen_foothold_ids
        cold_total += first.qp_count
        warm_total += again.qp_count
    assert cold_total >= 20
    assert warm_total < cold_total


def test_budget_returns_flagged_incumbent() -> None:
    exact = MPFC(PARAMS)
    budgeted = MPFC(dataclasses.replace(PARAMS, max_qps=2))
    hits = 0
    for inst in random_instances(10, 60, seed=21):
        full = solve(exact, inst)
        if not full or full.qp_count <= 3:
            continue
        sol = solve(budgeted, inst)
        assert sol.qp_count <= 3  # the budget is checked before each node
        if sol.status is MPFCStatus.BUDGET:
            hits += 1
            if sol:
                assert sol.cost >= full.cost - 1e-9 * max(1.0, full.cost)
                assert sol.lower_bound <= full.cost + 1e-9 * max(1.0, full.cost)
            else:
                assert "budget" in sol.reason
    assert hits >= 3


def test_time_budget_uses_injected_clock() -> None:
    """A fake clock that advances 1 s per reading exhausts a 0.5 s budget at once."""
    ticks = iter(np.arange(0.0, 1e6, 1.0))
    exact = MPFC(PARAMS)
    budgeted = MPFC(dataclasses.replace(PARAMS, time_budget_s=0.5),
                    clock=lambda: float(next(ticks)))
    for inst in random_instances(10, 60, seed=21):
        if solve(exact, inst).qp_count < 3:
            continue
        sol = solve(budgeted, inst)
        assert sol.status is MPFCStatus.BUDGET
        assert sol.qp_count < 3
        assert sol.solve_time_s >= 1.0  # measured with the injected clock
        break
    else:
        pytest.fail("no instance needed a search")


def test_infeasible_terrain_gives_typed_result() -> None:
    mpfc = MPFC(PARAMS)
    x0 = mpfc.reference_state("left", (0.3, 0.0), 0.2)
    far = [square(5.0, 0.0, 0.2, fid=1)]
    sol = mpfc.solve(x0, np.zeros(3), "left", far, (0.3, 0.0), 0.2)
    assert not sol and sol.status is MPFCStatus.INFEASIBLE
    assert "within 1.8 m" in sol.reason
    assert np.isinf(sol.cost) and np.all(np.isnan(sol.footsteps_world))
    # Reachable, but only on the stance foot's own side: no crossing forbids every assignment.
    crossing = [square(0.2, 0.30, 0.1, fid=2), square(0.4, 0.55, 0.1, fid=3)]
    sol = mpfc.solve(x0, np.zeros(3), "left", crossing, (0.3, 0.0), 0.2)
    assert not sol and sol.status is MPFCStatus.INFEASIBLE
    assert "no foothold assignment is feasible" in sol.reason
    assert sol.problem is not None and not solve_brute_force(sol.problem).feasible


def test_end_of_swing_box_holds_the_next_step() -> None:
    mpfc = MPFC(PARAMS)
    v = (0.3, 0.0)
    ground = [square(0.0, 0.0, 3.0)]
    x0 = mpfc.reference_state("left", v, 0.3)
    first = mpfc.solve(x0, np.zeros(3), "left", ground, v, 0.3)
    pushed = mpfc.reference_state("left", v, 0.2) + np.array([0.08, -0.05, 0.0, 4.0])
    late = mpfc.solve(pushed, np.zeros(3), "left", ground, v, 0.2)
    box = PARAMS.end_of_swing_box_m
    d = np.abs(late.footsteps_world[0, :2] - first.footsteps_world[0, :2])
    assert np.all(d <= box + 1e-9)
    mpfc.reset()
    free = mpfc.solve(pushed, np.zeros(3), "left", ground, v, 0.2)
    assert np.max(np.abs(free.footsteps_world[0, :2] - first.footsteps_world[0, :2])) > box
    assert late.cost > free.cost


def test_three_d_footholds_and_yaw() -> None:
    """Tilted, raised footholds: the step lies on the plane; yaw rotates the plan."""
    mpfc = MPFC(PARAMS)
    checked = 0
    for inst in random_instances(5, 30, seed=3):
        mpfc.reset()
        sol = solve(mpfc, inst)
        if not sol:
            continue
        check_plan(sol, inst)
        R = rot_z(inst.yaw_rad)
        np.testing.assert_allclose(sol.footsteps_world,
                                   inst.stance_foot + sol.footsteps_stance @ R.T, atol=1e-12)
        checked += 1
    assert checked >= 20


def test_pruning_rule_against_shapely() -> None:
    rng = np.random.default_rng(4)
    mpfc = MPFC(PARAMS)
    inst = random_instances(15, 1, seed=8)[0]
    extra = [square(*rng.uniform(-6, 6, 2), 0.2, fid=500 + i) for i in range(20)]
    fhs = inst.footholds + extra
    R = rot_z(inst.yaw_rad)
    anchor = np.array([0.2, -0.3])
    kept, dist = select_footholds(fhs, inst.stance_foot, R, anchor, 1.8, 7)
    anchor_w = inst.stance_foot[:2] + R[:2, :2] @ anchor
    ref = np.array([shapely.geometry.Polygon(f.vertices[:, :2]).distance(
        shapely.geometry.Point(anchor_w)) for f in fhs])
    np.testing.assert_allclose(dist, ref, atol=1e-9)
    within = np.flatnonzero(ref <= 1.8)
    want = sorted(within[np.argsort(ref[within], kind="stable")][:7].tolist())
    assert kept.source_index.tolist() == want
    assert kept.n == min(7, len(within))
    # The solver never uses a foothold it pruned.
    sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, fhs, inst.v_des,
                     inst.t_remaining_s, yaw_rad=inst.yaw_rad)
    assert sol.n_footholds_used <= PARAMS.max_footholds
    assert all(i < len(inst.footholds) or ref[i] <= 1.8 for i in sol.chosen_foothold_indices)


def test_fast_condensing_matches_generic_recursion() -> None:
    mpfc = MPFC(PARAMS)
    for inst in random_instances(5, 10, seed=9):
        prob = _problem(mpfc, inst)
        a, b = condense(prob), condense(prob, tail_structure(prob))
        np.testing.assert_allclose(b.miqp.H, a.miqp.H, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(b.miqp.f, a.miqp.f, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(b.miqp.G, a.miqp.G, atol=1e-12)
        np.testing.assert_allclose(b.miqp.bu, a.miqp.bu, atol=1e-12)
        assert b.miqp.r == pytest.approx(a.miqp.r, rel=1e-11, abs=1e-9)


def test_same_inputs_same_result() -> None:
    inst = random_instances(7, 1, seed=2)[0]
    a, b = solve(MPFC(PARAMS), inst), solve(MPFC(PARAMS), inst)
    np.testing.assert_array_equal(a.footsteps_world, b.footsteps_world)
    np.testing.assert_array_equal(a.ankle_torques_nm, b.ankle_torques_nm)
    assert a.qp_count == b.qp_count


def test_hard_com_box_option() -> None:
    mpfc = MPFC(dataclasses.replace(PARAMS, com_box_slack_weight=0.0))
    for inst in random_instances(3, 20, seed=6):
        sol = solve(mpfc, inst)
        assert sol.com_slack_m == 0.0
        if sol:
            assert sol.problem is not None
            ref = solve_brute_force(sol.problem)
            assert abs(sol.cost - ref.cost) <= 1e-7 * max(1.0, ref.cost)


def test_bad_input_raises() -> None:
    mpfc = MPFC(PARAMS)
    ok = dict(x0=np.zeros(4), stance_foot=np.zeros(3), stance_side="left",
              footholds=[square(0, 0, 1)], v_des=(0.2, 0.0), t_remaining_s=0.2)
    for key, bad, exc in [("x0", [0.0, np.nan, 0, 0], ValueError), ("x0", np.zeros(3), ValueError),
                          ("stance_foot", np.zeros(2), ValueError),
                          ("stance_side", "both", ValueError),
                          ("v_des", (np.inf, 0.0), ValueError),
                          ("t_remaining_s", 0.5, ValueError), ("t_remaining_s", -0.1, ValueError),
                          ("footholds", [object()], TypeError)]:
        with pytest.raises(exc):
            mpfc.solve(**{**ok, key: bad})


def test_params_validate_and_load() -> None:
    p = from_mapping(MPFCParams, {"n_modes": 2, "q_diag": [2, 2, 0.02, 0.02]})
    assert p.n_modes == 2 and p.q_diag == (2.0, 2.0, 0.02, 0.02)
    with pytest.raises(ConfigError, match="valid keys"):
        from_mapping(MPFCParams, {"horizon": 3})
    for bad in ({"big_m": 0.0}, {"n_knots": 1}, {"reset_hold": "x"}, {"q_diag": [1, 1, 1, -1]}):
        with pytest.raises(ConfigError):
            from_mapping(MPFCParams, bad)


def test_two_mode_horizon_and_zoh_reset() -> None:
    """Other horizon and reset options still match brute force."""
    params = dataclasses.replace(PARAMS, n_modes=2, n_knots=5, reset_hold="zoh")
    mpfc = MPFC(params)
    rng = np.random.default_rng(12)
    for _ in range(20):
        inst = random_instance(rng, mpfc, 6)
        mpfc.reset()
        sol = solve(mpfc, inst)
        assert sol.problem is not None
        ref = solve_brute_force(sol.problem)
        assert bool(sol) == ref.feasible
        if sol:
            assert abs(sol.cost - ref.cost) <= 1e-7 * max(1.0, ref.cost)
            check_plan(sol, inst)


def test_binding_big_m_rows_stay_exact() -> None:
    """With a small M the relaxed rows of unchosen footholds bind: leaves re-solve with them."""
    tight = MPFC(dataclasses.replace(PARAMS, big_m=0.6))
    loose = MPFC(PARAMS)
    changed = 0
    for inst in random_instances(5, 40, seed=13):
        sol = solve(tight, inst)
        assert sol.problem is not None
        ref = solve_brute_force(sol.problem)
        assert bool(sol) == ref.feasible
        if not sol:
            continue
        assert abs(sol.cost - ref.cost) <= 1e-7 * max(1.0, ref.cost)
        base = solve(loose, inst)
        if not base or sol.cost > base.cost * (1 + 1e-6) + 1e-9:
            changed += 1
    assert changed >= 3  # the tight rows really changed those optima


def test_lazy_corners_and_containment_match_direct_computation() -> None:
    """Corners given on demand by the selection equal those recomputed in the stance frame."""
    from controller_client.mpfc_bnb import corners_from_halfspaces

    mpfc = MPFC(PARAMS)
    rng = np.random.default_rng(17)
    for inst in random_instances(7, 6, seed=13):
        prob = _problem(mpfc, inst)
        miqp = condense(prob).miqp
        V, ok = miqp.corners()
        V_ref, ok_ref = corners_from_halfspaces(prob.fh.Fs, prob.fh.cs, prob.fh.row_start)
        np.testing.assert_array_equal(ok, ok_ref)
        np.testing.assert_allclose(V, V_ref, atol=1e-9)
        z = rng.normal(0.0, 0.5, miqp.nz)
        z[miqp.p_cols[0]] = V_ref[0] * 0.999 + V_ref[1] * 0.001  # near a corner, inside
        inside = miqp.containing_all(z)
        for j in range(miqp.n_steps):
            assert np.flatnonzero(inside[:, j]).tolist() == miqp.containing(j, z)
        assert inside[0, 0] == bool(ok_ref[0])


def test_fast_condensing_states_match_generic_map() -> None:
    """The fast path's states (no Gx formed) equal X0 + Gx z of the generic recursion."""
    mpfc = MPFC(PARAMS)
    rng = np.random.default_rng(23)
    for inst in random_instances(5, 6, seed=21):
        prob = _problem(mpfc, inst)
        generic, fast = condense(prob), condense(prob, tail_structure(prob))
        z = rng.normal(0.0, 1.0, generic.miqp.nz)
        X = (generic.X0.reshape(-1) + generic.Gx.reshape(-1, z.shape[0]) @ z).reshape(
            prob.N, prob.K, 4)
        np.testing.assert_allclose(fast.states(z), X, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(generic.states(z), X, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(fast.Gx, generic.Gx, atol=1e-12)
        np.testing.assert_allclose(fast.X0, generic.X0, rtol=1e-11, atol=1e-9)


def test_node_cutoff_prunes_exactly_above_the_optimum() -> None:
    """DAQP's objective bound (with its offset) cuts a QP off only above its optimum."""
    from controller_client.mpfc_bnb import _NodeSolver

    mpfc = MPFC(PARAMS)
    checked = 0
    for inst in random_instances(5, 10, seed=31):
        prob = _problem(mpfc, inst)
        miqp = condense(prob).miqp
        solver = _NodeSolver(miqp)
        for assign in ((0, 1), (2, 3), (4, 0)):
            z, cost = solver.solve(assign)
            if z is None:
                continue
            eps = 1e-6 * max(1.0, abs(cost))
            z_hi, cost_hi = solver.solve(assign, cutoff=cost + eps)
            assert z_hi is not None and cost_hi == pytest.approx(cost, rel=1e-9, abs=1e-9)
            z_lo, cost_lo = solver.solve(assign, cutoff=cost - eps)
            assert z_lo is None and cost_lo == float("inf")
            checked += 1
    assert checked >= 10


STEP_LIMIT_M = 0.22


def step_lengths_x(sol: MPFCSolution) -> np.ndarray:
    """Sagittal (stance/yaw-frame x) component of every planned step, stance foot first."""
    P = sol.footsteps_stance
    return np.diff(np.concatenate([[0.0], P[:, 0]]))


@pytest.mark.parametrize("n_footholds", [3, 6])
def test_step_length_limit_against_brute_force(n_footholds: int) -> None:
    """50 seeded terrains with the step-length rows: brute-force optimum, every step within."""
    params = dataclasses.replace(PARAMS, max_step_length_m=STEP_LIMIT_M)
    mpfc, free = MPFC(params), MPFC(PARAMS)
    n_feasible = n_binding = 0
    for inst in random_instances(n_footholds, 50, seed=41):
        mpfc.reset()
        free.reset()
        sol, feasible = solve_like_brute_force(mpfc, inst)
        if not feasible:
            continue
        n_feasible += 1
        assert np.all(np.abs(step_lengths_x(sol)) <= STEP_LIMIT_M + 1e-7)
        unc = solve(free, inst)
        if unc and np.max(np.abs(step_lengths_x(unc))) > STEP_LIMIT_M + 1e-6:
            n_binding += 1
            assert sol.cost >= unc.cost - 1e-7 * max(1.0, abs(unc.cost))
    assert n_feasible >= 30
    assert n_binding >= 5


def test_step_length_limit_binds_on_a_long_stride() -> None:
    """Flat ground at 0.75 m/s: the reference stride exceeds 0.25 m; the limit cuts it."""
    foot = np.array([0.0, 0.0, 0.0])
    ground = square(0.0, 0.0, 3.0, fid=4)
    v = np.array([0.75, 0.0])
    free = MPFC(PARAMS)
    x0 = free.reference_state("left", v, 0.2)
    unc = free.solve(x0, foot, "left", [ground], v, 0.2)
    assert unc
    assert np.max(np.abs(step_lengths_x(unc))) > 0.3
    lim = MPFC(dataclasses.replace(PARAMS, max_step_length_m=0.25))
    sol = lim.solve(x0, foot, "left", [ground], v, 0.2)
    assert sol.status is MPFCStatus.OPTIMAL
    dx = step_lengths_x(sol)
    assert np.all(np.abs(dx) <= 0.25 + 1e-7)
    assert np.max(np.abs(dx)) == pytest.approx(0.25, abs=1e-6)  # active
    assert sol.cost > unc.cost
    assert sol.problem is not None
    ref = solve_brute_force(sol.problem)
    assert abs(sol.cost - ref.cost) <= 1e-7 * max(1.0, abs(ref.cost))


def test_step_length_limit_validates() -> None:
    for bad in (0.0, -0.3, float("nan"), True, "0.4"):
        with pytest.raises(ConfigError):
            MPFCParams(max_step_length_m=bad)  # type: ignore[arg-type]
    assert MPFCParams(max_step_length_m=0.45).max_step_length_m == 0.45


@pytest.mark.parametrize("n_footholds", [5, 15])
def test_child_bounds_never_exceed_the_child_qp(n_footholds: int) -> None:
    """Keys of the search (half-space and dual bounds) against every child's QP solved."""
    from controller_client.mpfc_bnb import _Geometry, _NodeSolver

    mpfc = MPFC(PARAMS)
    n_checked = n_tighter = 0
    for inst in random_instances(n_footholds, 12, seed=53):
        prob = _problem(mpfc, inst)
        miqp = condense(prob).miqp
        S, nf = miqp.n_steps, miqp.n_footholds
        solver = _NodeSolver(miqp)
        geo = _Geometry(miqp, miqp.step_metric())
        parents = [tuple([-1] * S)]
        parents += [tuple(a if jj == j else -1 for jj in range(S))
                    for j in range(S) for a in range(nf)]
        for parent in parents:
            z, cost = solver.solve(parent)
            if z is None:
                continue
            lam = solver.last_lam.copy()
            free = [j for j in range(S) if parent[j] < 0]
            half = geo.deltas(free, z)
            dual = geo.deltas(free, z, lam, solver.rows_full)
            assert np.all(dual >= half - 1e-9 * max(1.0, cost))
            for fi, j in enumerate(free):
                for i in range(nf):
                    child = parent[:j] + (i,) + parent[j + 1:]
                    _, child_cost = solver.solve(child)
                    assert cost + dual[fi, i] <= child_cost + 1e-9 * max(1.0, abs(child_cost))
                    n_checked += 1
                    if np.isfinite(child_cost) and dual[fi, i] > 1.5 * half[fi, i] + 1.0:
                        n_tighter += 1
    assert n_checked >= 500
    assert n_tighter >= 20  # the multipliers really tighten some keys


@pytest.mark.parametrize("n_footholds", [5, 15])
def test_root_child_projection_matches_daqp(n_footholds: int) -> None:
    """The projection that solves a child of the unconstrained root equals DAQP's child QP
    (solution, cost and multipliers)."""
    from controller_client.mpfc_bnb import _child_by_projection, _NodeSolver

    mpfc = MPFC(PARAMS)
    n_projected = n_declined = 0
    for inst in random_instances(n_footholds, 30, seed=61):
        prob = _problem(mpfc, inst)
        miqp = condense(prob).miqp
        z_unc = miqp.unconstrained_minimiser()
        if not miqp.satisfies_general_rows(z_unc):
            continue
        root_cost = miqp.objective(z_unc)
        solver = _NodeSolver(miqp)
        S, nf = miqp.n_steps, miqp.n_footholds
        for j in range(S):
            for a in range(nf):
                child = tuple(a if jj == j else -1 for jj in range(S))
                z_ref, cost_ref = solver.solve(child)
                got = _child_by_projection(miqp, j, a, z_unc, root_cost)
                if got is None:
                    n_declined += 1
                    continue
                n_projected += 1
                z, cost, rows, mus = got
                assert z_ref is not None  # the projection found a feasible point
                assert cost == pytest.approx(cost_ref, rel=1e-9, abs=1e-9)
                assert cost == pytest.approx(miqp.objective(z), rel=1e-9, abs=1e-9)
                np.testing.assert_allclose(z, z_ref, atol=1e-9)
                # The multipliers are DAQP's (the same rows active, the same values).
                lam = np.zeros(solver.n_rows)
                lam[solver.row_index(j, a, rows)] = mus
                np.testing.assert_allclose(lam, solver.last_lam, rtol=1e-6,
                                           atol=1e-6 * max(1.0, float(np.abs(lam).max())))
    assert n_projected >= 100
    assert n_declined >= 5  # the general rows (CoM box, no crossing) decline some


def _alip_rhs_with_moment(x: np.ndarray, cop_xy: np.ndarray, u: float, d: np.ndarray,
                          alip: object) -> np.ndarray:
    """ALIP about the stance foot written out by hand, the CoP at ``cop_xy`` from it, plus
    the constant moments ``d = (sagittal, lateral)`` on ``L_y`` and ``L_x``."""
    m, H, g = alip.mass_kg, alip.com_height_m, alip.gravity_mps2  # type: ignore[attr-defined]
    rx, ry = x[0] - cop_xy[0], x[1] - cop_xy[1]
    return np.array([x[3] / (m * H), -x[2] / (m * H), -m * g * ry + d[1],
                     m * g * rx + u + d[0]])


@pytest.mark.parametrize("hold", ["foh", "zoh"])
def test_disturbance_plan_matches_integrated_alip_with_the_moment(hold: str) -> None:
    """With ``disturbance_moment_nm`` the planned states are those of the ALIP ODE with the
    constant moments added (solve_ivp through every single stance with the planned ankle
    torques, and through each double stance with the CoP moving as the reset map assumes),
    and they differ from the undisturbed plan's by far more than the tolerance."""
    from scipy.integrate import solve_ivp

    params = dataclasses.replace(PARAMS, reset_hold=hold)
    mpfc = MPFC(params)
    alip = mpfc.alip
    ivp = {"method": "DOP853", "rtol": 1e-12, "atol": 1e-12}
    d = np.array([6.4, -2.5])
    t_ds = params.t_ds_s
    insts = random_instances(3, 6, seed=41)
    checked = 0
    for inst in insts:
        mpfc.reset()
        sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                         inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad,
                         disturbance_moment_nm=tuple(d))
        if not sol:
            continue
        prob = sol.problem
        assert prob is not None and prob.disturbance_nm is not None
        X, U, P = sol.states, sol.ankle_torques_nm, sol.footsteps_stance
        x = inst.x0.astype(float)
        prev = np.zeros(2)
        for n in range(prob.N):
            np.testing.assert_allclose(X[n, 0], x, atol=1e-7)
            for k in range(prob.K - 1):
                r = solve_ivp(lambda s, y, u=U[n, k]: _alip_rhs_with_moment(
                    y, np.zeros(2), u, d, alip), (0.0, prob.dt[n]), x, **ivp)
                x = r.y[:, -1]
                np.testing.assert_allclose(X[n, k + 1], x, atol=1e-7)
            if n < prob.N - 1:
                step = P[n, :2] - prev

                def cop(s: float, st: np.ndarray = step) -> np.ndarray:
                    return s / t_ds * st if hold == "foh" else st

                r = solve_ivp(lambda s, y: _alip_rhs_with_moment(y, cop(s), 0.0, d, alip),
                              (0.0, t_ds), x, **ivp)
                x = r.y[:, -1] - np.r_[step, 0.0, 0.0]
                prev = P[n, :2]
        plain = solve(MPFC(params), inst)
        assert plain
        assert float(np.max(np.abs(plain.states - X))) > 1e-3
        checked += 1
    assert checked >= 4


@pytest.mark.parametrize("n_footholds", [1, 3, 5])
def test_disturbance_optimum_against_brute_force(n_footholds: int) -> None:
    """With a disturbance the fast condensing's optimum equals the brute-force enumeration
    on the generic recursion (cost 1e-7 relative), whose cost is the paper's objective on
    the returned (disturbed) states."""
    mpfc = MPFC(PARAMS)
    rng = np.random.default_rng([43, n_footholds])
    n_feasible = 0
    for inst in random_instances(n_footholds, 40, seed=43):
        d = tuple(rng.uniform(-8.0, 8.0, 2))
        mpfc.reset()
        sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                         inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad,
                         disturbance_moment_nm=d)
        assert sol.problem is not None
        ref = solve_brute_force(sol.problem)
        assert bool(sol) == ref.feasible, sol.reason
        if not ref.feasible:
            continue
        n_feasible += 1
        assert sol.status is MPFCStatus.OPTIMAL
        assert abs(sol.cost - ref.cost) <= 1e-7 * max(1.0, abs(ref.cost))
        assert paper_cost(sol) == pytest.approx(sol.cost, rel=1e-8, abs=1e-8)
    assert n_feasible >= 25


def test_disturbance_fast_condensing_matches_generic_recursion() -> None:
    """With a disturbance the fast path's free response, cost and states equal the generic
    recursion's (the disturbance enters the tail through x_{1,K} and its own part)."""
    mpfc = MPFC(PARAMS)
    rng = np.random.default_rng(47)
    for inst in random_instances(4, 6, seed=47):
        prob = _problem(mpfc, inst, disturbance_moment_nm=(5.0, 1.5))
        generic, fast = condense(prob), condense(prob, tail_structure(prob))
        z = rng.normal(0.0, 1.0, generic.miqp.nz)
        X = (generic.X0.reshape(-1) + generic.Gx.reshape(-1, z.shape[0]) @ z).reshape(
            prob.N, prob.K, 4)
        np.testing.assert_allclose(fast.states(z), X, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(fast.X0, generic.X0, rtol=1e-11, atol=1e-9)
        for a, b in ((fast.miqp.H, generic.miqp.H), (fast.miqp.f, generic.miqp.f)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-6)
        assert fast.miqp.r == pytest.approx(generic.miqp.r, rel=1e-9)
        np.testing.assert_allclose(fast.miqp.bu, generic.miqp.bu, rtol=1e-11, atol=1e-9)


def test_zero_disturbance_is_the_paper_model_and_bad_disturbance_raises() -> None:
    """``(0, 0)`` builds no disturbance terms and returns the default call's plan exactly;
    NaN, inf or a wrong shape raise ``ValueError``."""
    inst = random_instances(3, 1, seed=53)[0]
    a = solve(MPFC(PARAMS), inst)
    b = MPFC(PARAMS).solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                           inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad,
                           disturbance_moment_nm=(0.0, 0.0))
    assert b.problem is not None and b.problem.Ed is None and b.problem.disturbance_nm is None
    assert a.cost == b.cost
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.footsteps_world, b.footsteps_world)
    mpfc = MPFC(PARAMS)
    for bad in ((float("nan"), 0.0), (0.0, float("inf")), (1.0,), (1.0, 2.0, 3.0)):
        with pytest.raises(ValueError, match="disturbance_moment_nm"):
            mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                       inst.v_des, inst.t_remaining_s, disturbance_moment_nm=bad)
