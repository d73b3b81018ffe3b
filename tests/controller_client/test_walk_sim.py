"""Closed-loop walking in PyBullet: flat ground, stepping in place, push, determinism,
stale footholds and the mapping service over foothold_api. All ``slow``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from controller_client.cli_walk import WalkSetup, simulate_walk  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.mark.timeout(240)
def test_flat_ground_half_metre_per_second_for_ten_seconds() -> None:
    res = simulate_walk(WalkSetup(terrain="flat", speed_mps=0.5, duration_s=10.0, seed=0))
    s = res.summary
    assert not s["fell"], s
    assert s["sim_time_s"] == pytest.approx(10.0, abs=0.01)
    assert s["velocity_error_mps"] < 0.1, s
    assert s["touchdowns"] >= 15
    assert s["osc_failures"] == 0


@pytest.mark.timeout(240)
def test_stepping_in_place() -> None:
    res = simulate_walk(WalkSetup(terrain="flat", speed_mps=0.0, duration_s=8.0, seed=0))
    s = res.summary
    assert not s["fell"], s
    assert s["touchdowns"] >= 12
    assert abs(s["mean_velocity_mps"]) < 0.2, s


@pytest.mark.timeout(240)
def test_same_seed_same_trajectory_other_seed_differs() -> None:
    runs = [simulate_walk(WalkSetup(speed_mps=0.3, duration_s=1.5, seed=s)).log
            for s in (7, 7, 8)]
    a, b, c = (r.path() for r in runs)
    np.testing.assert_array_equal(a, b)
    assert [t.time_s for t in runs[0].touchdowns] == [t.time_s for t in runs[1].touchdowns]
    assert not np.array_equal(a, c)
