"""The ``footholds`` command: dispatch and ``config show``."""

from __future__ import annotations

import json
import pathlib

import pytest

from footholds.cli import config_sections, main


def test_config_show_prints_every_section(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show", "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == set(config_sections())
    for name, cls in config_sections().items():
        assert isinstance(out[name], dict), name
        assert cls.__dataclass_fields__.keys() == out[name].keys()


def test_config_show_rejects_unknown_section(tmp_path: pathlib.Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("no_such_section: {}\n")
    assert main(["config", "show", "--config", str(f)]) == 2
    assert "unknown section" in capsys.readouterr().err


def test_no_command_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: footholds" in capsys.readouterr().out
