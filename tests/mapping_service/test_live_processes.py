"""Three processes over loopback: the mapping service (pipeline source), a sensor process
streaming a recording at its recorded rate, and this test as the subscriber.

Rates and latencies here are asserted loosely (a shared 2-core machine); the
figures themselves come from ``footholds bench mapping``.
"""

from __future__ import annotations

import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from footholds_benchmarks.bench_mapping import live_figures

from datasets.sim_recording import RecordingConfig, record_simulation
from foothold_api.messages import FootholdSet, ServiceStatus
from foothold_api.transport import (
    ChannelEndpoints,
    FootholdSubscriber,
    RequestClient,
    free_base_port,
)

pytestmark = pytest.mark.slow

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("live-proc") / "curb-3s"
    record_simulation(out, RecordingConfig(terrain="curb", seconds=3.0, seed=2))
    return out


def _start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _stop(p: subprocess.Popen[str], sig: int = signal.SIGTERM) -> str:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        out, _ = p.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    return out or ""


def _collect(sub: FootholdSubscriber, seconds: float) -> list[tuple[int, FootholdSet]]:
    got: list[tuple[int, FootholdSet]] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        fs = sub.receive(timeout_s=0.05)
        if fs is not None:
            got.append((time.monotonic_ns(), fs))
    return got


def _status(req: RequestClient) -> ServiceStatus:
    st = req.request("status", timeout_s=5.0, retries=2)
    assert isinstance(st, ServiceStatus)
    return st


def test_service_sensor_subscriber_and_a_killed_sensor(recording: pathlib.Path) -> None:
    base = f"tcp://127.0.0.1:{free_base_port()}"
    ep = ChannelEndpoints.from_base(base)
    service = _start(["-m", "mapping_service", "--source", "pipeline", "--bind", base,
                      "--duration-s", "90"])
    sensor = None
    try:
        with FootholdSubscriber(ep.footholds) as sub, RequestClient(ep.request) as req:
            assert _status(req).state == "waiting_for_data"
            sensor = _start(["-m", "datasets.cli_stream", str(recording), "--connect", base,
                             "--rate", "1", "--loop"])
            got = _collect(sub, 6.0)
            fresh = [(t, fs) for t, fs in got if fs.footholds]
            assert len(fresh) > 20, f"only {len(fresh)} sets with footholds in 6 s"
            # Per newly processed frame (distinct map stamp, first set carrying it), after the
            # benchmark's documented one-second warm-up; republished sets counted apart.
            fig = live_figures([(t, fs.map_stamp_ns, fs.source_age_s) for t, fs in got])
            rate_hz = fig["rate_hz"]
            lat_ms = fig["latency_ms"]
            assert fig["new_frames"] > 20, fig["new_frames"]
            # Target (benchmark): >= 30 Hz and p99 <= 50 ms; here only that it works live.
            print(f"live: {rate_hz:.1f} Hz new sets, end-to-end latency median "
                  f"{np.median(lat_ms):.1f} ms, p99 {np.percentile(lat_ms, 99):.1f} ms; "
                  f"{fig['republished']} republished sets")
            assert rate_hz > 5.0, rate_hz
            assert float(np.percentile(lat_ms, 50)) < 1000.0, lat_ms
            st = _status(req)
            assert st.state == "running"
            assert st.counters["source_frames_processed"] > 10
            assert st.counters["source_frames_received"] >= st.counters["source_frames_processed"]
            assert {"map_update", "segmentation", "total"} <= set(st.stage_latency_ms)
            assert st.last_foothold_seq >= 0
            assert fresh[-1][1].drift_sigma_m >= 0.0

            # Kill the sensor mid-stream: sets keep coming (heartbeat) and show their age.
            _stop(sensor, signal.SIGKILL)
            sensor = None
            time.sleep(0.2)
            silent = _collect(sub, 2.5)
            assert silent, "no heartbeat while the sensor is silent"
            assert max(fs.source_age_s for _, fs in silent) > 1.0
            # Nothing new is processed once the frames queued before the kill (and
            # those still in the socket) are drained: no new stamp after the first second.
            late = [fs for t, fs in silent if t > silent[0][0] + 1_000_000_000]
            assert late, "no heartbeat late in the silence"
            assert len({fs.map_stamp_ns for fs in late}) == 1, [fs.map_stamp_ns for fs in late]
            assert _status(req).state == "stale"

            # Restart the sensor: fresh sets again, no crash.
            sensor = _start(["-m", "datasets.cli_stream", str(recording), "--connect", base,
                             "--rate", "1", "--loop"])
            again = _collect(sub, 4.0)
            newest = max(fs.map_stamp_ns for _, fs in silent)
            back = [fs for _, fs in again if fs.map_stamp_ns > newest]
            assert len(back) > 10
            assert min(fs.source_age_s for fs in back) < 0.5
            assert any(fs.footholds for fs in back)
            assert service.poll() is None, "the service died"
            st = _status(req)
            assert st.state == "running"
    finally:
        if sensor is not None:
            _stop(sensor)
        out = _stop(service)
    assert "Traceback" not in out, out
    assert "point clouds received" in out


def test_replay_with_mcap_record_out(recording: pathlib.Path, tmp_path: pathlib.Path) -> None:
    """``footholds map --source replay:PATH --rate 0 --record-out DIR --record-format mcap``."""
    from datasets.readers import RosbagReader
    from mapping_service.record_out import read_sets

    out_dir = tmp_path / "sets"
    proc = subprocess.run(
        [sys.executable, "-m", "mapping_service", "--source", f"replay:{recording}", "--rate",
         "0", "--bind", "tcp://127.0.0.1:0", "--record-out", str(out_dir), "--record-format",
         "mcap"], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    n_frames = sum(1 for _ in RosbagReader(recording))
    assert f"replayed {n_frames} frames" in proc.stdout
    sets = read_sets(out_dir)
    assert f"{len(sets)} sets written" in proc.stdout
    # Rate 0: every frame is processed before the next is sent, so each has its set.
    stamps = sorted({fs.map_stamp_ns for fs in sets})
    assert len(stamps) == n_frames
    assert [fs.header.seq for fs in sets] == list(range(len(sets)))
    assert sum(1 for fs in sets if fs.footholds) > n_frames // 2
