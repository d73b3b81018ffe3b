"""``footholds record``, ``footholds dataset`` and the built-in recording cache."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from datasets import builtin
from datasets.errors import DatasetError
from datasets.readers import RosbagReader
from datasets.sim_recording import RecordingConfig
from footholds.cli import main

TINY = RecordingConfig(terrain="curb", seconds=0.2, width_px=20, height_px=12)


def test_record_command(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "curb"
    args = ["record", "--terrain", "curb", "--seconds", "0.3", "--width", "24", "--height",
            "14", "--seed", "3", "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert "10 camera frames, 30 states" in capsys.readouterr().out
    frames = list(RosbagReader(out))
    assert len(frames) == 10 and frames[0].cloud.image_shape == (14, 24)
    # Refuses to overwrite, then replaces with --overwrite.
    assert main(args) == 2
    assert "exists already" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--no-noise"]) == 0
    assert main(["dataset", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "frames: 10 over 0.270 s" in text and "10 with ground truth" in text
    # --overwrite never removes a folder that is not a recording.
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    assert main(["record", "--seconds", "0.1", "--out", str(other), "--overwrite",
                 "--quiet"]) == 2
    assert (other / "keep.txt").exists()


def test_record_config_file_and_bad_key(tmp_path: pathlib.Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "rec.yaml"
    cfg.write_text("recording:\n  terrain: flat\n  seconds: 0.1\n  width_px: 16\n"
                   "  height_px: 9\n")
    out = tmp_path / "flat"
    assert main(["record", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    assert "(flat, 0.1 s" in capsys.readouterr().out
    cfg.write_text("recording:\n  terain: flat\n")
    assert main(["record", "--config", str(cfg), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "unknown key 'terain'" in capsys.readouterr().err


def test_builtin_generated_once_and_cached(tmp_path: pathlib.Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(builtin.BUILTIN, "tiny", TINY)
    monkeypatch.setenv("FOOTHOLDS_CACHE", str(tmp_path / "cache"))
    calls = []
    p1 = builtin.builtin_recording("tiny", seed=1, progress=lambda d, t: calls.append(d))
    assert p1.parent == tmp_path / "cache" / "recordings"
    assert calls and calls[-1] == 20
    mtime = (p1 / f"{p1.name}.mcap").stat().st_mtime_ns
    p2 = builtin.builtin_recording("tiny", seed=1, progress=lambda d, t: calls.append(-1))
    assert p2 == p1 and -1 not in calls  # cached: not generated again
    assert (p1 / f"{p1.name}.mcap").stat().st_mtime_ns == mtime
    # Generated in a private folder and renamed: no leftovers.
    assert sorted(q.name for q in p1.parent.iterdir()) == [p1.name]
    # Another seed is another recording; the same seed elsewhere gives the same bytes.
    p3 = builtin.builtin_recording("tiny", seed=2)
    assert p3 != p1
    p4 = builtin.builtin_recording("tiny", seed=1, cache=tmp_path / "other")
    assert (p4 / f"{p4.name}.mcap").read_bytes() == (p1 / f"{p1.name}.mcap").read_bytes()
    frames = list(builtin.open_builtin("tiny", seed=1))
    assert len(frames) == 7
    assert all(np.isfinite(f.cloud.sensor_pose).all() for f in frames)
    with pytest.raises(DatasetError, match="unknown built-in recording 'nope'"):
        builtin.builtin_recording("nope")


def test_builtin_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dataset", "builtin", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in builtin.BUILTIN)


@pytest.mark.slow
def test_builtin_stairs_recording(tmp_path: pathlib.Path) -> None:
    """The real built-in stairs recording: ground truth and drift as configured."""
    path = builtin.builtin_recording("stairs", cache=tmp_path)
    reader = RosbagReader(path)
    frames = list(reader)
    cfg = builtin.BUILTIN["stairs"]
    # Frames at state samples 0, 3, 6, ... of the 100 Hz walk.
    assert len(frames) == len(range(0, int(round(cfg.seconds / 0.01)), 3))
    drift_z = [f.state.base_pose[2, 3] - f.truth.state.base_pose[2, 3] for f in frames]
    # Upward touchdown jumps dominate the drift over a walk of several steps.
    assert drift_z[-1] > 0.01


def test_dataset_info_on_foreign_bag_and_config_sections(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    from test_foreign_bags import _Scene, _write_ros2

    bag = tmp_path / "robot"
    _write_ros2(bag, _Scene(4), "mcap")
    cfg = tmp_path / "reader.yaml"
    cfg.write_text("dataset_reader:\n  topics:\n    tf: /robot/tf\n"
                   "    tf_static: /robot/tf_static\n    odom_frame: map\n")
    assert main(["dataset", "info", str(bag), "--cloud-topic", "/robot/front/points",
                 "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "cloud topic: /robot/front/points" in out and "frames: 4 over" in out
    # Without the TF topic names no pose is found: every cloud is skipped.
    assert main(["dataset", "info", str(bag)]) == 0
    assert "clouds skipped for want of a pose: 4" in capsys.readouterr().out
    assert main(["config", "show", "--format", "json"]) == 0
    shown = capsys.readouterr().out
    assert '"dataset_reader"' in shown and '"recording"' in shown
