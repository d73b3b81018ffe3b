"""Closed-loop walking in PyBullet: flat ground, stepping in place, push, determinism,
stale footholds and the mapping service over foothold_api. All ``slow``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from controller_client.cli_walk import WalkSetup, simulate_walk  # noqa: E402
from controller_client.walker import WalkerConfig  # noqa: E402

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
    """Zero commanded speed for 8 s. Uses the CoM-based ALIP momentum, which measured
    3/3 seeds in place where the contact-point momentum measured 0/3 (docs/walking.md)."""
    res = simulate_walk(WalkSetup(terrain="flat", speed_mps=0.0, duration_s=8.0, seed=0,
                                  walker=WalkerConfig(alip_momentum="com")))
    s = res.summary
    assert not s["fell"], s
    assert s["touchdowns"] >= 12
    assert abs(s["mean_velocity_mps"]) < 0.2, s


def check_push_recovery(impulse_ns: float, seed: int, walker: WalkerConfig | None = None) -> None:
    res = simulate_walk(WalkSetup(speed_mps=0.5, duration_s=8.0, seed=seed,
                                  push=(4.0, np.array([0.0, impulse_ns, 0.0])),
                                  walker=walker or WalkerConfig()))
    s = res.summary
    assert not s["fell"], s
    assert s["sim_time_s"] == pytest.approx(8.0, abs=0.01)
    # the push really moved the robot sideways: lateral CoM speed right after it
    t = np.array(res.log.times_s)
    vy = np.array(res.log.com_velocity)[:, 1]
    after = (t > 4.0) & (t < 4.05)
    assert vy[after].max() > 0.5 * impulse_ns / 32.0
    assert s["velocity_error_mps"] < 0.1


@pytest.mark.timeout(240)
def test_recovers_from_lateral_push() -> None:
    """A 7 N s lateral impulse on the pelvis (0.22 m/s of the 32 kg robot's velocity) at
    4 s while walking at 0.5 m/s with the default (zero-order-hold) MPFC: no fall, the walk
    goes on at the commanded speed (3/3 seeds measured; 10 N s fell, docs/walking.md)."""
    check_push_recovery(7.0, seed=1)


@pytest.mark.timeout(240)
def test_recovers_from_larger_lateral_push_with_first_order_hold() -> None:
    """10 N s (0.31 m/s) with the paper's first-order-hold reset, the load moved over the
    whole double stance and the 50 ms touchdown fallback of the second round: 3/3 seeds
    measured (this setting falls at 0.75 m/s; with the default immediate fallback it fell,
    seed 1 at 4.6 s, and with the sagittal ALIP residual fed forward, the default since the
    fifth round, at 6.7 s: this setting keeps it off, docs/walking.md)."""
    check_push_recovery(10.0, seed=1,
                        walker=WalkerConfig(mpfc_reset_hold="foh", ds_load_transfer_s=0.1,
                                            touchdown_late_s=0.05, alip_residual_gain=0.0))


@pytest.mark.timeout(240)
def test_flat_ground_three_quarters_metre_per_second() -> None:
    """The benchmark's flat case: 10 s at 0.75 m/s without a fall, touchdowns within 2 cm
    of the MPFC footsteps."""
    res = simulate_walk(WalkSetup(terrain="flat", speed_mps=0.75, duration_s=10.0, seed=3))
    s = res.summary
    assert not s["fell"], s
    assert s["sim_time_s"] == pytest.approx(10.0, abs=0.01)
    assert s["velocity_error_mps"] < 0.1, s
    err = [float(np.linalg.norm((t.position - t.target)[:2])) for t in res.log.touchdowns[1:]]
    assert np.median(err) < 0.02


@pytest.mark.timeout(300)
def test_curb_up_and_down() -> None:
    """The benchmark's 9 cm curb up and down at 0.5 m/s: reaches 1 m past the course's end,
    no fall, every touchdown on a true face."""
    from controller_client.cli_walk import course_end_x, terrain_params
    from sim.terrain import make_terrain

    name, params = terrain_params("curb")
    goal = course_end_x(make_terrain(name, **params)) + 1.0
    res = simulate_walk(WalkSetup(terrain="curb", speed_mps=0.5, duration_s=20.0, seed=2,
                                  goal_x_m=goal))
    s = res.summary
    assert s["reached_goal"], s
    assert s["touchdowns_off_footholds"] == 0, s


@pytest.mark.timeout(400)
def test_short_stairs_descent_with_the_reach_cap() -> None:
    """The benchmark's 15 cm x 0.5 m stairs at 0.5 m/s, seed 9 (its descent fell with the
    sixth round's walker: the leading leg at full stretch 10 cm above the lower tread), with
    the seventh round's settings (the defaults since, given explicitly here): reaches 1 m
    past the course's end, no fall, every touchdown on a true face, and every step down
    lands within 3 cm of its target height."""
    from controller_client.cli_walk import course_end_x, terrain_params
    from sim.terrain import make_terrain

    name, params = terrain_params("stairs_short")
    goal = course_end_x(make_terrain(name, **params)) + 1.0
    cfg = WalkerConfig(step_reach_m=0.88, step_down_com_weight_gain=5.0)
    res = simulate_walk(WalkSetup(terrain="stairs_short", speed_mps=0.5, duration_s=20.0,
                                  seed=9, goal_x_m=goal, walker=cfg))
    s = res.summary
    assert s["reached_goal"], s
    assert s["touchdowns_off_footholds"] == 0, s
    tds = res.log.touchdowns
    # a step down: the target 10 cm or more below where the other foot (the stance) stood
    downs = [b for a, b in zip(tds, tds[1:], strict=False) if b.target[2] < a.position[2] - 0.1]
    assert len(downs) == 3  # one per riser
    high = [round(float(td.position[2] - td.target[2]), 3) for td in downs]
    assert max(high) < 0.03, high


@pytest.mark.timeout(240)
def test_same_seed_same_trajectory_other_seed_differs() -> None:
    runs = [simulate_walk(WalkSetup(speed_mps=0.3, duration_s=1.5, seed=s)).log
            for s in (7, 7, 8)]
    a, b, c = (r.path() for r in runs)
    np.testing.assert_array_equal(a, b)
    assert [t.time_s for t in runs[0].touchdowns] == [t.time_s for t in runs[1].touchdowns]
    assert not np.array_equal(a, c)


class _SilentAfter:
    """True footholds whose age grows without bound after ``t_silent_s`` (a dead service)."""

    def __init__(self, terrain: object, t_silent_s: float) -> None:
        from controller_client.walker import TerrainFootholds

        self.inner = TerrainFootholds(terrain)
        self.t_silent_s = t_silent_s

    def latest(self, now_s: float, robot_xy: np.ndarray) -> tuple[list, float]:
        fhs, _ = self.inner.latest(min(now_s, self.t_silent_s), robot_xy)
        return list(fhs), max(0.0, now_s - self.t_silent_s)

    def send_state(self, state: object) -> None:
        pass


@pytest.mark.timeout(240)
def test_stale_footholds_keep_last_then_stop() -> None:
    """Footholds stop at 2 s: kept while younger than 1 s, then the walker plans on the plane
    under the stance foot and slows to a stop without falling."""
    res = simulate_walk(WalkSetup(speed_mps=0.4, duration_s=6.0, seed=0,
                                  source_factory=lambda t: _SilentAfter(t, 2.0)))
    s = res.summary
    counts = s["foothold_policy"]
    assert counts.get("fresh", 0) > 0 and counts.get("stale", 0) > 0 and counts.get("stop", 0) > 0
    # 1 s of "stale" at 100 Hz (only single-stance ticks solve): between 50 and 100 solves
    assert 40 <= counts["stale"] <= 100
    assert not s["fell"], s
    v = np.array(res.log.com_velocity)
    assert abs(v[-1000:, 0].mean()) < 0.15


@pytest.mark.timeout(300)
def test_footholds_from_the_mapping_service_over_foothold_api() -> None:
    pytest.importorskip("mapping_service.truth_source")
    res = simulate_walk(WalkSetup(speed_mps=0.3, duration_s=3.0, seed=0, footholds="service"))
    s = res.summary
    assert not s["fell"], s
    assert s["foothold_policy"].get("fresh", 0) > 0.9 * sum(s["foothold_policy"].values())
    assert res.log.footholds_seen
