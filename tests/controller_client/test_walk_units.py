"""Walker pieces without simulation: plane, stale-footholds policy, sources, config."""

from __future__ import annotations

import numpy as np
import pytest

from controller_client.walker import (
    ServiceFootholds,
    WalkerConfig,
    clip_to_disc,
    edge_margins,
    entry_edge,
    flat_foothold_under,
    foothold_policy,
    inset_foothold,
    inset_foothold_by_edge,
    least_inclined_plane,
    reach_limited_com_height,
)
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold, FootholdSet, Header


def _random_foothold(rng: np.random.Generator) -> ConvexFoothold:
    from scipy.spatial import ConvexHull

    pts = rng.uniform(-0.5, 0.5, (8, 2)) + rng.uniform(-1.0, 1.0, 2)
    hull = pts[ConvexHull(pts).vertices]
    normal = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 1.0])
    normal /= np.linalg.norm(normal)
    return ConvexFoothold.from_polygon(hull, normal=tuple(normal), offset=rng.uniform(-0.2, 0.3))


def test_entry_edge_against_dense_sampling() -> None:
    """The first point of the segment inside the foothold (fine sampling as reference), on
    the foothold's plane; None when the start is inside or the segment misses it."""
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(60):
        f = _random_foothold(rng)
        start = np.append(rng.uniform(-2.0, 2.0, 2), 0.0)
        target = np.append(rng.uniform(-2.0, 2.0, 2), 0.1)
        got = entry_edge(f, start, target)
        ts = np.linspace(0.0, 1.0, 20001)
        xy = start[:2] + ts[:, None] * (target - start)[:2]
        inside = np.asarray(f.contains_xy(xy))
        if bool(inside[0]) or not inside.any():
            assert got is None
            continue
        hits += 1
        assert got is not None
        ref = xy[np.argmax(inside)]
        assert np.linalg.norm(got[:2] - ref) < 2e-4 * np.linalg.norm(target - start) + 1e-9
        assert got[2] == pytest.approx(float(f.height_at(got[:2])), abs=1e-12)
    assert hits >= 5


def test_clip_to_disc_keeps_the_part_within_reach() -> None:
    rng = np.random.default_rng(6)
    fhs = [_random_foothold(rng) for _ in range(12)]
    center, radius = np.array([0.2, -0.1]), 0.8
    kept = clip_to_disc(fhs, center, radius)
    assert 0 < len(kept) < len(fhs) + 1
    for i, g in kept:
        assert np.all(np.linalg.norm(g.vertices[:, :2] - center, axis=1) <= radius + 1e-9)
        assert np.all(fhs[i].contains_xy(g.vertices[:, :2], tol=1e-7))
        np.testing.assert_allclose(g.normal, fhs[i].normal, atol=1e-12)
        assert g.offset == pytest.approx(fhs[i].offset)
    # a foothold is dropped exactly when no sampled point of it lies in the disc
    kept_idx = {i for i, _ in kept}
    for i, f in enumerate(fhs):
        pts = rng.uniform(-3.0, 3.0, (20000, 2))
        pts = pts[np.asarray(f.contains_xy(pts))]
        near = np.linalg.norm(pts - center, axis=1) < radius * np.cos(np.pi / 24) - 0.02
        if near.any():
            assert i in kept_idx


def test_least_inclined_plane_against_brute_force() -> None:
    """The slope (k_x, k_y) of smallest norm with k . p_xy = p_z (grid search reference)."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        p = rng.uniform(-0.6, 0.6, 3)
        kx, ky = least_inclined_plane(p)
        assert kx * p[0] + ky * p[1] == pytest.approx(p[2], abs=1e-12)
        # brute force along the line of valid slopes: k = k0 + s * perp
        perp = np.array([-p[1], p[0]]) / np.hypot(p[0], p[1])
        k0 = np.array([kx, ky])
        norms = [np.linalg.norm(k0 + s * perp) for s in np.linspace(-1, 1, 2001)]
        assert np.linalg.norm(k0) <= min(norms) + 1e-12
    assert least_inclined_plane(np.array([0.0, 0.0, 0.1])) == (0.0, 0.0)


def test_stale_policy_thresholds() -> None:
    cfg = WalkerConfig()
    assert foothold_policy(0.0, cfg) == "fresh"
    assert foothold_policy(0.2, cfg) == "fresh"
    assert foothold_policy(0.2001, cfg) == "stale"
    assert foothold_policy(1.0, cfg) == "stale"
    assert foothold_policy(1.0001, cfg) == "stop"
    assert foothold_policy(float("nan"), cfg) == "stop"


def test_service_source_age_grows_without_new_sets() -> None:
    fs = FootholdSet(Header(seq=0, stamp_ns=0), (flat_foothold_under(np.zeros(3)),),
                     source_age_s=0.05)
    queue = [fs]
    src = ServiceFootholds(lambda timeout: queue.pop() if queue else None)
    assert src.latest(0.0, np.zeros(2)) is not None
    got = src.latest(0.5, np.zeros(2))
    assert got is not None
    assert got[1] == pytest.approx(0.55)
    assert ServiceFootholds(lambda t: None).latest(0.0, np.zeros(2)) is None


def test_flat_foothold_contains_point() -> None:
    f = flat_foothold_under(np.array([1.0, -2.0, 0.3]), 0.5)
    assert bool(f.contains_xy(np.array([1.2, -2.1])))
    assert float(f.height_at(np.array([1.0, -2.0]))) == pytest.approx(0.3)


def test_inset_by_edge_equal_margins_match_the_uniform_inset() -> None:
    rng = np.random.default_rng(8)
    for _ in range(10):
        f = _random_foothold(rng)
        a = inset_foothold(f, 0.05)
        b = inset_foothold_by_edge(f, [0.05] * len(f.vertices))
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert b.area_m2 == pytest.approx(a.area_m2, rel=1e-9)
    with pytest.raises(ValueError):
        inset_foothold_by_edge(f, [0.05])


def test_edge_margins_mark_the_side_next_to_a_higher_face() -> None:
    """Two treads of a stair (0 up to 0.15 at x = 1): only the lower tread's front edge and
    nothing of the upper tread gets the wall margin; the inset band is 0.16 + 0.11 wide."""
    from foothold_api.messages import ConvexFoothold

    low = ConvexFoothold.from_polygon([[0, -1], [1, -1], [1, 1], [0, 1]], (0, 0, 1), 0.0)
    high = ConvexFoothold.from_polygon([[1, -1], [2, -1], [2, 1], [1, 1]], (0, 0, 1), 0.15)
    m = edge_margins([low, high], 0.11, 0.16)
    front = [k for k, v in enumerate(low.vertices[:, :2])
             if v[0] == pytest.approx(1.0)
             and low.vertices[(k + 1) % 4, 0] == pytest.approx(1.0)]
    assert m[0] == [0.16 if k in front else 0.11 for k in range(4)]
    assert m[1] == [0.11] * 4
    g_low = inset_foothold_by_edge(low, m[0])
    g_high = inset_foothold_by_edge(high, m[1])
    assert g_low is not None and g_high is not None
    assert g_high.vertices[:, 0].min() - g_low.vertices[:, 0].max() == pytest.approx(0.27)


@pytest.mark.parametrize("heading", [(1.0, 0.0), (-1.0, 0.0)])
def test_edge_margins_back_of_a_tread_stepped_down_onto(heading: tuple[float, float]) -> None:
    """The same two treads walked down (heading -x: the lower tread's edge at x = 1 is its
    back, the nosing above it behind the heel) get ``back_wall_margin_m`` there; walked up
    (+x) the wall margin; the upper tread never."""
    from foothold_api.messages import ConvexFoothold

    low = ConvexFoothold.from_polygon([[0, -1], [1, -1], [1, 1], [0, 1]], (0, 0, 1), 0.0)
    high = ConvexFoothold.from_polygon([[1, -1], [2, -1], [2, 1], [1, 1]], (0, 0, 1), 0.15)
    m = edge_margins([low, high], 0.11, 0.12, back_wall_margin_m=0.14,
                     heading_xy=np.array(heading))
    k_edge = [k for k in range(4) if low.vertices[k, 0] == pytest.approx(1.0)
              and low.vertices[(k + 1) % 4, 0] == pytest.approx(1.0)]
    want = 0.12 if heading[0] > 0 else 0.14
    assert m[0] == [want if k in k_edge else 0.11 for k in range(4)]
    assert m[1] == [0.11] * 4


@pytest.mark.parametrize("bad", [dict(mpfc_rate_hz=300.0), dict(stale_limit_s=0.1),
                                 dict(touchdown_min_fraction=1.5), dict(com_height_m=-1.0),
                                 dict(max_step_m=-0.1),
                                 dict(com_height_blend_s=-0.1), dict(swing_edge_waypoint="up"),
                                 dict(step_crouch_gain=1.5), dict(mpfc_max_step_length_m=0.0),
                                 dict(mpfc_max_step_length_m=-0.4),
                                 dict(alip_residual_gain=-0.5), dict(alip_residual_alpha=0.0),
                                 dict(alip_residual_alpha=1.5),
                                 dict(alip_residual_horizon_gain=-0.1),
                                 dict(alip_residual_horizon_gain=2.5),
                                 dict(step_down_crouch_gain=1.5),
                                 dict(foothold_margin_down_m=-0.1),
                                 dict(com_height_blend_down_s=-0.1),
                                 dict(com_height_blend_up_s=-0.1),
                                 dict(step_reach_m=0.1), dict(step_reach_m=float("nan")),
                                 dict(step_reach_floor_m=0.0),
                                 dict(step_down_com_weight_gain=0.5), dict(knee_floor_rad=2.0)])
def test_config_validation(bad: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        WalkerConfig(**bad)


@pytest.mark.parametrize("mode", ["contact", "com"])
def test_sagittal_x_ly_matches_the_alip_state(mode: str) -> None:
    """The per-tick residual's input (from the centroidal momentum the dynamics pass computed)
    equals ``alip_state``'s x and L_y (its own pinocchio centroidal-momentum call) on random
    states, stance feet and headings."""
    sim_biped = pytest.importorskip("sim.biped")
    from controller_client.mpfc import MPFC, MPFCParams
    from controller_client.osc import BipedOsc
    from controller_client.robot import RobotSample
    from controller_client.walker import Walker

    model = sim_biped.biped_model()
    osc = BipedOsc(sim_biped.generate_urdf(model), model.joint_names, model.torque_limits_nm)
    walker = Walker(osc, MPFC(MPFCParams(mass_kg=model.total_mass_kg)),
                    footholds=ServiceFootholds(lambda: None, lambda s: None),
                    config=WalkerConfig(alip_momentum=mode))
    rng = np.random.default_rng(3)
    names = model.joint_names
    for _ in range(5):
        s = RobotSample(time_s=0.0, base_position=np.array([0.3, -0.2, 0.9]),
                        base_quat_wxyz=np.array([0.95, 0.02, -0.03, 0.3]) / np.linalg.norm(
                            [0.95, 0.02, -0.03, 0.3]),
                        base_linear_velocity=rng.normal(scale=0.5, size=3),
                        base_angular_velocity=rng.normal(scale=0.5, size=3),
                        joint_names=names,
                        joint_positions=model.nominal_vector() + rng.normal(scale=0.1,
                                                                            size=len(names)),
                        joint_velocities=rng.normal(scale=1.0, size=len(names)))
        osc.wbm.set_from_sample(s)
        walker.stance_foot = rng.normal(scale=0.3, size=3)
        walker.yaw = float(rng.uniform(-np.pi, np.pi))
        x, ly = walker.sagittal_x_ly()
        ref = walker.alip_state()
        assert x == pytest.approx(ref[0], abs=1e-12)
        assert ly == pytest.approx(ref[3], rel=1e-10, abs=1e-10)


def test_touchdown_on_face_uses_the_resting_foot() -> None:
    """A foot landing heel first on a lower tread (frame 3.7 cm up, measured) counts by where
    it rests; a resting foot whose heel overhangs the nosing does not; without a resting pose
    the first-contact frame decides."""
    terrain_mod = pytest.importorskip("sim.terrain")
    from controller_client.cli_walk import touchdown_on_face
    from controller_client.walker import Touchdown

    stairs = terrain_mod.make_terrain("stairs", rise_m=0.15, tread_m=0.5, n_steps=3,
                                      direction="up_down")  # tread at z 0.30 on x 3.5-4.0
    pitched = np.array([3.597, 0.3, 0.337])
    td = Touchdown(7.674, "left", pitched, pitched.copy())
    assert not touchdown_on_face(stairs, td)  # no resting pose: the first contact decides
    td.settled_toe, td.settled_heel = np.array([3.684, 0.3, 0.30]), np.array([3.504, 0.3, 0.30])
    assert touchdown_on_face(stairs, td)
    assert not touchdown_on_face(stairs, td, at="first")
    td.settled_toe, td.settled_heel = np.array([3.55, 0.3, 0.30]), np.array([3.37, 0.3, 0.30])
    assert not touchdown_on_face(stairs, td)  # the heel 13 cm over the upper tread's nosing
    # resting across the nosing at x 3.5: heel on the upper tread, toe on the lower one
    td.settled_toe, td.settled_heel = np.array([3.56, 0.3, 0.30]), np.array([3.44, 0.3, 0.45])
    assert bool(np.all(stairs.is_on_steppable_face(np.stack([td.settled_toe, td.settled_heel]),
                                                   tol_m=0.02)))
    assert not touchdown_on_face(stairs, td)
    with pytest.raises(ValueError):
        touchdown_on_face(stairs, td, at="middle")


def test_bench_walker_overrides_parse_and_validate() -> None:
    """``footholds bench walk --walker KEY=VALUE``: numbers become floats, other values
    strings; unknown fields, values the config rejects and items without ``=`` raise."""
    from footholds_benchmarks.bench_walk import parse_walker_overrides

    got = parse_walker_overrides(["alip_residual_horizon_gain=0.5", "swing_edge_waypoint=off"])
    assert got == {"alip_residual_horizon_gain": 0.5, "swing_edge_waypoint": "off"}
    assert parse_walker_overrides([]) == {}
    for bad in (["no_such_field=1"], ["alip_residual_horizon_gain=3"]):
        with pytest.raises(ConfigError):
            parse_walker_overrides(bad)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_walker_overrides(["alip_residual_horizon_gain"])


@pytest.mark.parametrize(("ff", "h"), [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.5, 2.0), (0.0, 0.0)])
def test_walker_passes_the_residual_to_the_mpfc(ff: float, h: float) -> None:
    """With a residual profile of 6.4 N m on every tick: the MPFC gets ``d = h 6.4`` as its
    sagittal disturbance, and ``L_y`` gets ``ff`` times the residual's momentum over the rest
    of the profile minus ``d t_remaining`` (the current stance counted once)."""
    walker, _, _ = _walker_on_the_biped(
        WalkerConfig(alip_residual_gain=ff, alip_residual_horizon_gain=h))
    mpfc = walker.mpfc  # type: ignore[attr-defined]
    calls: list[tuple[np.ndarray, tuple[float, float]]] = []

    class Recording:
        def __getattr__(self, name: str) -> object:
            return getattr(mpfc, name)

        def solve(self, x0: np.ndarray, *args: object, **kw: object) -> object:
            calls.append((np.array(x0, dtype=float), kw["disturbance_moment_nm"]))  # type: ignore[arg-type]
            return mpfc.solve(x0, *args, **kw)  # type: ignore[arg-type]

    walker.mpfc = Recording()  # type: ignore[attr-defined]
    assert (walker.residual is None) == (ff == 0 and h == 0)
    dt, k = 1e-3, 100
    n_profile = 0
    if walker.residual is not None:
        walker.residual.profile[:] = 6.4
        n_profile = len(walker.residual.profile)
        assert n_profile == 640  # 2 T_ss at 1 kHz
    walker.ticks_in_phase = k
    raw = walker.alip_state()[3]
    walker._solve_mpfc(0.0)
    assert len(calls) == 1
    x0, d = calls[0]
    t_rem = 0.32 - k * dt
    assert d == (pytest.approx(h * 6.4, rel=1e-12), 0.0)
    assert walker.last_disturbance_nm == pytest.approx(h * 6.4, rel=1e-12)
    expect = raw + ff * (6.4 * (n_profile - k - 1) * dt - h * 6.4 * t_rem)
    assert x0[3] == pytest.approx(expect, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize(("down_s", "up_s", "next_down", "next_to_up", "tb"), [
    (None, None, True, False, 0.1), (0.2, None, True, False, 0.2),
    (0.2, None, False, False, 0.1), (0.0, None, True, False, 0.0),
    (None, 0.05, False, True, 0.05), (None, 0.05, False, False, 0.1),
    (0.2, 0.05, True, True, 0.2), (None, 0.05, True, True, 0.1)])
def test_com_height_blend_uses_its_own_time_next_to_a_step(
        down_s: float | None, up_s: float | None, next_down: bool, next_to_up: bool,
        tb: float) -> None:
    """The CoM-height target ``H - crouch - gap0 (1 + cos(pi min(1, t / tb))) / 2`` in single
    stance, with ``tb`` = ``com_height_blend_down_s`` when the stance's next footstep goes
    down and it is set, else ``com_height_blend_up_s`` when the stance is next to a step up
    (and not before a step down) and it is set, else ``com_height_blend_s``; ``H - crouch``
    in double stance."""
    sim_biped = pytest.importorskip("sim.biped")
    from controller_client.mpfc import MPFC, MPFCParams
    from controller_client.osc import BipedOsc
    from controller_client.walker import Walker

    model = sim_biped.biped_model()
    osc = BipedOsc(sim_biped.generate_urdf(model), model.joint_names, model.torque_limits_nm)
    walker = Walker(osc, MPFC(MPFCParams(mass_kg=model.total_mass_kg)),
                    footholds=ServiceFootholds(lambda t: None, lambda s: None),
                    config=WalkerConfig(com_height_blend_s=0.1, com_height_blend_down_s=down_s,
                                        com_height_blend_up_s=up_s))
    walker.phase = "single"
    walker._crouch, walker._com_gap0, walker._next_down = 0.15, -0.12, next_down
    walker._next_to_up = next_to_up
    for k in (0, 30, 70, 100, 150, 250):
        walker.ticks_in_phase = k
        t = k * 1e-3
        f = 1.0 if tb <= 0 else min(1.0, t / tb)
        want = 0.85 - 0.15 - (0.0 if tb <= 0 else -0.12 * 0.5 * (1.0 + np.cos(np.pi * f)))
        assert walker._com_height_reference() == pytest.approx(want, abs=1e-12)
    walker.phase = "double"
    assert walker._com_height_reference() == pytest.approx(0.70, abs=1e-12)


def test_reach_limited_com_height_against_brute_force() -> None:
    """The bound is the largest plane height ``h`` at which every hip (CoM + offset, the CoM
    on the plane ``z = k_x x + k_y y + h``) is within ``reach`` of its ankle: found by bisection
    on the distances themselves; at the bound the binding leg is exactly at full reach."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        k = int(rng.integers(1, 4))
        xy = rng.uniform(-0.2, 0.2, 2)
        hips = np.column_stack([rng.uniform(-0.08, 0.08, k), rng.uniform(-0.15, 0.15, k),
                                rng.uniform(0.0, 0.06, k)])
        ankles = np.column_stack([rng.uniform(-0.4, 0.4, k), rng.uniform(-0.3, 0.3, k),
                                  rng.uniform(-0.2, 0.1, k)])
        kx, ky = (float(v) for v in rng.uniform(-0.6, 0.6, 2))
        reach = float(rng.uniform(0.8, 1.0))
        got = reach_limited_com_height(xy, hips, ankles, kx, ky, reach)

        plane_z = kx * xy[0] + ky * xy[1]
        rel = hips - ankles + np.array([xy[0], xy[1], plane_z])

        def dists(h: float, rel: np.ndarray = rel) -> np.ndarray:
            return np.linalg.norm(rel + np.array([0.0, 0.0, h]), axis=1)  # type: ignore[no-any-return]

        lo, hi = 0.0, 3.0  # every hip is above its ankle on this range
        assert np.all(dists(lo) <= reach) and np.any(dists(hi) > reach)
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.all(dists(mid) <= reach) else (lo, mid)
        assert got == pytest.approx(lo, abs=1e-9)
        assert float(dists(got).max()) == pytest.approx(reach, abs=1e-9)


def test_reach_limited_com_height_out_of_reach_and_bad_input() -> None:
    hips, ankles = np.array([[0.0, 0.1, 0.03]]), np.array([[1.2, 0.1, -0.15]])
    assert reach_limited_com_height(np.zeros(2), hips, ankles, 0.0, 0.0, 0.94) == -np.inf
    for xy, o, a in ((np.zeros(3), hips, ankles), (np.zeros(2), hips[0], ankles[0]),
                     (np.zeros(2), hips, np.zeros((2, 3))),
                     (np.array([np.nan, 0.0]), hips, ankles)):
        with pytest.raises(ValueError):
            reach_limited_com_height(xy, o, a, 0.0, 0.0, 0.94)
    with pytest.raises(ValueError):
        reach_limited_com_height(np.zeros(2), hips, ankles, 0.0, 0.0, 0.0)


def _walker_on_the_biped(config: WalkerConfig) -> tuple[object, object, object]:
    """A walker on the project's biped (MPFC, OSC), its model set to the nominal posture
    moving forward at 0.4 m/s; returns ``(walker, osc, model)``."""
    sim_biped = pytest.importorskip("sim.biped")
    from controller_client.mpfc import MPFC, MPFCParams
    from controller_client.osc import BipedOsc
    from controller_client.robot import RobotSample
    from controller_client.walker import Walker

    model = sim_biped.biped_model()
    osc = BipedOsc(sim_biped.generate_urdf(model), model.joint_names, model.torque_limits_nm)
    walker = Walker(osc, MPFC(MPFCParams(mass_kg=model.total_mass_kg)),
                    footholds=ServiceFootholds(lambda t: None, lambda s: None), config=config)
    names = model.joint_names
    s = RobotSample(time_s=0.0, base_position=np.array([0.0, 0.0, 0.9]),
                    base_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
                    base_linear_velocity=np.array([0.4, 0.0, 0.0]),
                    base_angular_velocity=np.zeros(3), joint_names=names,
                    joint_positions=model.nominal_vector(), joint_velocities=np.zeros(len(names)))
    osc.wbm.set_from_sample(s)
    return walker, osc, model


def test_walker_caps_the_com_height_by_the_legs_reach() -> None:
    """A step 15 cm down: the walker's bound puts the swing hip (where it sits relative to
    the CoM now) exactly at ``step_reach_m`` from the ankle over the target (the ankle behind
    and above the foot frame by the spec's ``foot_offset_x_m`` and ``ankle_height_m``), the
    CoM where the MPFC plans it at the end of the stance; the CoM-height goal is H capped by
    it (not below the floor) in a stance next to a step down; none with ``step_reach_m``
    None."""
    from types import SimpleNamespace

    from controller_client.osc import yaw_rotation

    walker, osc, model = _walker_on_the_biped(WalkerConfig(step_reach_m=0.9))
    w = osc.wbm  # type: ignore[attr-defined]
    spec = model.spec  # type: ignore[attr-defined]
    walker.stance = "left"  # type: ignore[attr-defined]
    walker.stance_foot = w.frame_pose(osc.f_foot["left"])[:3, 3].copy()  # type: ignore[attr-defined]
    walker.yaw = 0.0  # type: ignore[attr-defined]
    walker.target = walker.stance_foot + np.array([0.30, -0.30, -0.15])  # type: ignore[attr-defined]
    walker.kx, walker.ky = least_inclined_plane(walker.target - walker.stance_foot)  # type: ignore[attr-defined]
    walker.swing_pitch = 0.0  # type: ignore[attr-defined]
    states = np.zeros((3, 5, 4))
    states[0, -1, :2] = (0.08, -0.12)
    h = walker._reach_height(SimpleNamespace(states=states), 0.9)  # type: ignore[attr-defined]
    assert walker._ankle_in_foot == pytest.approx(  # type: ignore[attr-defined]
        [-spec.foot_offset_x_m, 0.0, spec.ankle_height_m], abs=1e-9)
    com = w.com
    hip_r = np.asarray(w.data.oMi[w.model.getJointId("right_hip_pitch")].translation) - com
    c_td = walker.stance_foot + np.array(  # type: ignore[attr-defined]
        [0.08, -0.12, walker.kx * 0.08 + walker.ky * -0.12 + h])  # type: ignore[attr-defined]
    ankle = walker.target + yaw_rotation(0.0) @ np.array(  # type: ignore[attr-defined]
        [-spec.foot_offset_x_m, 0.0, spec.ankle_height_m])
    assert float(np.linalg.norm(c_td + hip_r - ankle)) == pytest.approx(0.9, abs=1e-9)
    assert 0.7 < h < 0.85  # the swing leg binds: the CoM comes down for this step
    walker.reach_height_m = h  # type: ignore[attr-defined]
    assert walker._com_height_goal() == 0.85  # type: ignore[attr-defined]  # a level stance
    walker._stepping_down = True  # type: ignore[attr-defined]
    assert walker._com_height_goal() == pytest.approx(h)  # type: ignore[attr-defined]
    walker.reach_height_m = 0.5  # type: ignore[attr-defined]
    assert walker._com_height_goal() == pytest.approx(0.7)  # type: ignore[attr-defined]
    walker.reach_height_m = 2.0  # type: ignore[attr-defined]
    assert walker._com_height_goal() == pytest.approx(0.85)  # type: ignore[attr-defined]
    off, _, _ = _walker_on_the_biped(WalkerConfig(step_reach_m=None))
    off.reach_height_m = 0.5  # type: ignore[attr-defined]
    off._stepping_down = True  # type: ignore[attr-defined]
    assert off._com_height_goal() == 0.85  # type: ignore[attr-defined]


@pytest.mark.parametrize("drop", [0.0, 0.15])
def test_step_down_raises_the_com_height_weight(drop: float) -> None:
    """A stance started after a step down by ``drop`` is marked as stepping down (not after a
    level step), and the OSC's CoM-height task weight is ``OscConfig.com_z``'s times
    ``OscReference.com_height_weight_scale``."""
    from controller_client.osc import OscReference

    walker, osc, _ = _walker_on_the_biped(WalkerConfig(step_down_com_weight_gain=5.0))
    foot = osc.wbm.frame_pose(osc.f_foot["left"])[:3, 3]  # type: ignore[attr-defined]
    walker._prev_stance_z = float(foot[2]) + drop  # type: ignore[attr-defined]
    walker._start_single("left", 0.0)  # type: ignore[attr-defined]
    assert walker._stepping_down == (drop > 0)  # type: ignore[attr-defined]
    base = osc.config.com_z.w  # type: ignore[attr-defined]
    for scale in (1.0, 5.0):
        ref = OscReference(stance_side="left", double_stance=False, stance_foot=foot,
                           com_height_m=0.85, com_height_weight_scale=scale)
        tasks, _ = osc.tasks_and_contacts(ref)  # type: ignore[attr-defined]
        com = next(t for t in tasks if t.name == "com_z")
        assert np.array_equal(com.weight, base * scale)
