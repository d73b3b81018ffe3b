"""The demo controller client: the kinematic walk, foothold heights, reconnecting to a service."""

from __future__ import annotations

import math
import os
import pathlib
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from controller_client.client import (
    ClientConfig,
    FootholdClient,
    foothold_height_at,
    walk_state,
)
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold, ServiceStatus
from foothold_api.transport import ChannelEndpoints, RequestClient, free_base_port

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_walk_alternates_stance_and_keeps_the_stance_foot_still() -> None:
    cfg = ClientConfig(speed_mps=0.6, step_period_s=0.4, double_stance_s=0.1,
                       stance_width_m=0.3, com_height_m=0.85)
    T = cfg.step_period_s
    for k in range(6):
        ts = k * T + (np.arange(8) + 0.3) * (T / 8)  # off the phase boundaries
        states = [walk_state(float(t), cfg) for t in ts]
        side = "left" if k % 2 == 0 else "right"
        assert {s.stance for s in states} == {side}
        st = np.array([s.foot_pose(side)[:3, 3] for s in states])
        # The stance foot does not move during its step and sits at x0 + v (k + 1/2) T.
        assert np.ptp(st, axis=0).max() == 0.0
        assert st[0, 0] == pytest.approx(0.6 * (k + 0.5) * T, abs=1e-12)
        assert st[0, 1] == pytest.approx(0.15 if side == "left" else -0.15, abs=1e-12)
        for s, t in zip(states, ts, strict=True):
            assert s.base_pose[0, 3] == pytest.approx(0.6 * t, abs=1e-12)
            assert s.base_pose[2, 3] == pytest.approx(0.85, abs=1e-12)
            in_ds = (t - k * T) < cfg.double_stance_s
            assert s.left_contact == (side == "left" or in_ds)
            assert s.right_contact == (side == "right" or in_ds)
    # The swing foot lands exactly where it stands in the next step, 2 v T further.
    end = walk_state(T - 1e-12, cfg).right_foot_pose[:3, 3]
    nxt = walk_state(T, cfg).right_foot_pose[:3, 3]
    np.testing.assert_allclose(end, nxt, atol=1e-9)
    # Peak clearance halfway through the swing phase.
    mid = walk_state(cfg.double_stance_s + 0.5 * (T - cfg.double_stance_s), cfg)
    assert mid.right_foot_pose[2, 3] == pytest.approx(cfg.swing_height_m, abs=1e-12)


def test_walk_follows_the_ground_it_is_given() -> None:
    cfg = ClientConfig()

    def ground(xy: np.ndarray) -> float | None:
        return 0.15 if xy[0] >= 0.5 else None  # a step at x = 0.5 m; unknown before

    s = walk_state(1.3, cfg, ground_z=ground)  # stance foot at x ~ 1.26 m
    st = s.stance_foot_pose
    assert st[2, 3] == 0.15 and s.base_pose[2, 3] == pytest.approx(1.0)
    s0 = walk_state(0.1, cfg, ground_z=ground)
    assert s0.stance_foot_pose[2, 3] == 0.0
    with pytest.raises(ConfigError):
        walk_state(-1.0, cfg)
    with pytest.raises(ConfigError):
        walk_state(float("nan"), cfg)


def test_foothold_height_at_takes_the_highest_containing_foothold() -> None:
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    low = ConvexFoothold.from_polygon(sq, (0, 0, 1), 0.1)
    n = np.array([0.0, 0.2, 1.0])
    tilted = ConvexFoothold.from_polygon(sq + [0.5, 0], n, 0.4)
    assert foothold_height_at([low, tilted], np.array([0.2, 0.5])) == pytest.approx(0.1)
    # In the overlap the tilted one is higher: on the plane n^ . p = b with n^ = n / |n|.
    nh = n / np.linalg.norm(n)
    z_t = (0.4 - nh[1] * 0.5) / nh[2]
    assert z_t > 0.1
    assert foothold_height_at([low, tilted], np.array([0.8, 0.5])) == pytest.approx(z_t)
    assert foothold_height_at([low, tilted], np.array([3.0, 0.5])) is None


def test_client_config_is_validated() -> None:
    with pytest.raises(ConfigError):
        ClientConfig(state_rate_hz=0)
    with pytest.raises(ConfigError):
        ClientConfig(double_stance_s=0.5, step_period_s=0.42)
    with pytest.raises(ConfigError):
        ClientConfig(keep_sets=0)


@pytest.fixture
def service_port(tmp_path: pathlib.Path) -> Iterator[int]:
    port = free_base_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    with open(tmp_path / "svc.log", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mapping_service", "--source", "truth:stairs", "--bind",
             f"tcp://127.0.0.1:{port}", "--duration-s", "120"],
            stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=env)
        try:
            yield port
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


def _walk(client: FootholdClient, t0: float, want_sets: int, max_ticks: int = 3000) -> float:
    t = t0
    for _ in range(max_ticks):
        client.tick(t)
        client.poll_footholds(timeout_s=0.01)
        t += 0.01
        if len(client.received) >= want_sets:
            return t
    raise AssertionError(f"only {len(client.received)} sets in {max_ticks} ticks")


def test_a_client_that_disconnects_and_reconnects_keeps_working(service_port: int) -> None:
    ep = ChannelEndpoints.from_base(f"tcp://127.0.0.1:{service_port}")
    first = FootholdClient(ep)
    try:
        assert first.wait_for_service(30.0)
        t = _walk(first, 0.0, 20)
        sent_first = first.sender.stats.sent
    finally:
        first.close()
    second = FootholdClient(ep)
    try:
        assert second.wait_for_service(10.0)
        _walk(second, t, 20)
        last = second.received[-1]
        # The reconnected client's sets follow its own states (window at its position).
        assert last.robot_xy is not None and last.robot_xy[0] >= 0.5 * t - 1e-9
        assert math.isfinite(last.latency_s) and last.latency_s >= 0
        summary = second.summary()
        assert summary.sets_received == len(second.received) and summary.heights_m
        st = second.request("status", timeout_s=1.0, retries=5)
        assert isinstance(st, ServiceStatus)
        assert st.counters["robot_states"] >= sent_first + 1
    finally:
        second.close()
    with RequestClient(ep.request) as rc:
        assert isinstance(rc.request("status", timeout_s=1.0, retries=5), ServiceStatus)
