"""``footholds eval`` as a command: two recordings in parallel processes, table, report, JSON."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

from datasets.sim_recording import RecordingConfig, record_simulation

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_eval_command_two_recordings_in_parallel(tmp_path: pathlib.Path) -> None:
    recs = []
    for terrain in ("flat", "curb"):
        out = tmp_path / f"{terrain}-rec"
        record_simulation(out, RecordingConfig(terrain=terrain, seconds=1.0, seed=4))
        recs.append(str(out))
    rep, js = tmp_path / "report", tmp_path / "eval.json"
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("pipeline:\n  drift:\n    method: stance_foot\n")
    res = subprocess.run([sys.executable, "-m", "footholds", "eval", *recs, "--report", str(rep),
                          "--json", str(js), "--jobs", "2", "--no-progress", "--config",
                          str(cfg), "--latency-clock", "thread"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "precision" in res.stdout and "flat-rec" in res.stdout and "curb-rec" in res.stdout
    assert f"report in {rep}" in res.stdout
    data = json.loads(js.read_text())
    names = [d["name"] for d in data["datasets"]]
    assert names == ["flat-rec", "curb-rec"]  # order of the arguments, not of completion
    for d in data["datasets"]:
        assert d["summary"]["frames"] == len(d["frames"]) == 34
        assert d["pipeline_config"]["drift"]["method"] == "stance_foot"
        assert d["summary"]["latency_clock"] == "thread"
        assert set(d["targets_met"]) >= {"safe_precision", "coverage_recall"}
    assert (rep / "summary.md").is_file() and (rep / "curb-rec" / "latency.png").is_file()
    bad = subprocess.run([sys.executable, "-m", "footholds", "eval", str(tmp_path / "nothing")],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode != 0 and "no such file" in (bad.stdout + bad.stderr)
