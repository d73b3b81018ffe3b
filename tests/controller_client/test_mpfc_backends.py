"""The branch-and-bound against Gurobi and cvxpy (SCIP) on the uncondensed MIQP.

Skipped when the solver is absent; Gurobi's pip licence is size-limited and
N = 3, K = 10 with up to 15 footholds fits.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from controller_client.mpfc import MPFC, MPFCParams, MPFCSolution
from controller_client.mpfc_backends import (
    BackendResult,
    GurobiMPFC,
    cvxpy_solver_available,
    gurobi_available,
    random_instance,
    solve_brute_force,
    solve_cvxpy,
)

PARAMS = MPFCParams()

needs_gurobi = pytest.mark.skipif(not gurobi_available(), reason="gurobipy or licence absent")


def _solved_with_gurobi(params: MPFCParams, seed: list[int], n_footholds: int,
                        count: int) -> Iterator[tuple[MPFCSolution, BackendResult]]:
    """Solve ``count`` seeded random instances with the project's MPFC and with Gurobi.

    Asserts both agree on feasibility and, when feasible, on the cost (1e-5
    relative, Gurobi's own tolerance); yields ``(solution, gurobi_result)`` for
    the feasible ones.
    """
    mpfc = MPFC(params)
    grb = GurobiMPFC(15, params.n_modes, params.n_knots)
    rng = np.random.default_rng(seed)
    try:
        for _ in range(count):
            inst = random_instance(rng, mpfc, n_footholds)
            mpfc.reset()
            sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                             inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad)
            assert sol.problem is not None
            g = grb.solve(sol.problem)
            assert g.feasible == bool(sol), (g.status, sol.reason)
            if g.feasible:
                assert abs(sol.cost - g.cost) <= 1e-5 * max(1.0, abs(g.cost))
                yield sol, g
    finally:
        grb.close()


@needs_gurobi
@pytest.mark.parametrize("n_footholds", [1, 3, 5, 10, 15])
def test_matches_gurobi(n_footholds: int) -> None:
    """Gurobi (tolerances 1e-9) on the same formulation: costs agree to 1e-5 relative."""
    agree = 0
    for sol, g in _solved_with_gurobi(PARAMS, [31, n_footholds], n_footholds, 12):
        # Gurobi's 3D footsteps lie on its chosen planes; heights agree when it
        # chose the same footholds.
        assert sol.problem is not None
        if g.assignment == tuple(int(np.flatnonzero(sol.problem.fh.source_index == i)[0])
                                 for i in sol.chosen_foothold_indices):
            assert g.footsteps is not None
            np.testing.assert_allclose(g.footsteps, sol.footsteps_stance, atol=2e-3)
            agree += 1
    assert agree >= 4


@needs_gurobi
def test_gurobi_model_is_reused_across_shapes() -> None:
    """One model, footholds of different counts and a hard box: still the brute-force optimum."""
    import dataclasses

    params = dataclasses.replace(PARAMS, com_box_slack_weight=0.0)
    mpfc = MPFC(params)
    grb = GurobiMPFC(8, params.n_modes, params.n_knots)
    rng = np.random.default_rng(7)
    try:
        for nf in (2, 8, 1, 5):
            inst = random_instance(rng, mpfc, nf)
            prob = mpfc.build_problem(inst.x0, inst.stance_foot, inst.stance_side,
                                      inst.footholds, inst.v_des, inst.t_remaining_s,
                                      yaw_rad=inst.yaw_rad)
            g, ref = grb.solve(prob), solve_brute_force(prob)
            assert g.feasible == ref.feasible
            if ref.feasible:
                assert abs(g.cost - ref.cost) <= 1e-5 * max(1.0, ref.cost)
        with pytest.raises(ValueError, match="exceed"):
            inst = random_instance(rng, mpfc, 12)
            grb.solve(mpfc.build_problem(inst.x0, inst.stance_foot, inst.stance_side,
                                         inst.footholds, inst.v_des, 0.3,
                                         yaw_rad=inst.yaw_rad))
    finally:
        grb.close()


def _cvxpy_solver() -> str | None:
    if cvxpy_solver_available("SCIP"):
        return "SCIP"
    if cvxpy_solver_available("GUROBI") and gurobi_available():
        return "GUROBI"
    return None


@pytest.mark.skipif(_cvxpy_solver() is None, reason="no mixed-integer QP solver for cvxpy")
def test_cvxpy_backend_matches_brute_force() -> None:
    """The cvxpy model (SCIP when installed, else Gurobi through cvxpy).

    A shorter horizon (N = 2, K = 5) keeps cvxpy's reformulation of the model
    under the size-limited Gurobi licence.
    """
    import dataclasses

    solver = _cvxpy_solver()
    assert solver is not None
    mpfc = MPFC(dataclasses.replace(PARAMS, n_modes=2, n_knots=5))
    rng = np.random.default_rng(17)
    for nf in (1, 3, 4):
        inst = random_instance(rng, mpfc, nf)
        prob = mpfc.build_problem(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                                  inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad)
        opts = {"MIPGap": 1e-9, "FeasibilityTol": 1e-9, "IntFeasTol": 1e-9} \
            if solver == "GUROBI" else {}
        res, ref = solve_cvxpy(prob, solver, **opts), solve_brute_force(prob)
        assert res.feasible == ref.feasible, res.status
        if ref.feasible:
            assert abs(res.cost - ref.cost) <= 1e-5 * max(1.0, ref.cost)


@needs_gurobi
@pytest.mark.parametrize("n_footholds", [3, 8])
def test_step_length_limit_matches_gurobi(n_footholds: int) -> None:
    """With ``max_step_length_m``: Gurobi's own step rows give the same optimum."""
    import dataclasses

    params = dataclasses.replace(PARAMS, max_step_length_m=0.22)
    n_feasible = 0
    for _, g in _solved_with_gurobi(params, [43, n_footholds], n_footholds, 25):
        n_feasible += 1
        assert g.footsteps is not None
        dx = np.diff(np.concatenate([[0.0], g.footsteps[:, 0]]))
        assert np.all(np.abs(dx) <= 0.22 + 1e-6)
    assert n_feasible >= 10


@needs_gurobi
@pytest.mark.parametrize("n_footholds", [3, 10])
def test_disturbance_matches_gurobi_on_the_uncondensed_model(n_footholds: int) -> None:
    """With a constant disturbance moment, Gurobi on the uncondensed dynamics (the moment
    as a constant in every knot row and every reset row) finds the project's optimum (cost
    1e-5 relative); the model reused across disturbances rebuilds its static rows."""
    mpfc = MPFC(PARAMS)
    grb = GurobiMPFC(15, PARAMS.n_modes, PARAMS.n_knots)
    rng = np.random.default_rng([59, n_footholds])
    n_feasible = 0
    try:
        for i in range(10):
            inst = random_instance(rng, mpfc, n_footholds)
            d = (0.0, 0.0) if i == 0 else tuple(rng.uniform(-8.0, 8.0, 2))
            mpfc.reset()
            sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                             inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad,
                             disturbance_moment_nm=d)
            assert sol.problem is not None
            g = grb.solve(sol.problem)
            assert g.feasible == bool(sol), (g.status, sol.reason)
            if g.feasible:
                n_feasible += 1
                assert abs(sol.cost - g.cost) <= 1e-5 * max(1.0, abs(g.cost))
    finally:
        grb.close()
    assert n_feasible >= 6
