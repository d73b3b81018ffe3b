"""The ``footholds`` command: dispatch and ``config show``."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

from footholds.cli import config_sections, main

REPO = pathlib.Path(__file__).resolve().parents[2]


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


def test_every_benchmark_module_is_discovered() -> None:
    from footholds_benchmarks.cli import discover

    files = sorted(p.stem[len("bench_"):] for p in (REPO / "benchmarks").glob("bench_*.py"))
    mods = discover()
    assert sorted(mods) == files
    for name, mod in mods.items():
        assert callable(mod.run) and callable(mod.add_arguments) and mod.HELP, name


def test_console_script_lists_the_package_subcommands() -> None:
    # Run from outside the repository, as a user would: catches packages shadowed
    # by same-named top-level packages of other distributions.
    exe = pathlib.Path(sys.executable).with_name("footholds")
    if not exe.exists():
        pytest.skip("console script not installed in this environment")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, cwd="/",
                         timeout=120, check=True).stdout
    for cmd in ("config", "map", "client", "segment", "record", "bench"):
        assert f"    {cmd} " in out, cmd
