"""``footholds terrain`` and the simulator's config sections."""

from __future__ import annotations

import argparse

import pytest

from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError
from sim import cli_sim
from sim.terrain import Terrain, make_terrain


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli_sim.register(parser.add_subparsers())
    return parser.parse_args(argv)


def test_terrain_command_writes_round_trippable_json(tmp_path, capsys) -> None:
    out = tmp_path / "t.json"
    args = _parse(["terrain", "stairs", "--set", "rise_m=0.1", "--set", "direction=down",
                   "--json", str(out)])
    assert args.func(args) == 0
    t = Terrain.from_json(out.read_text())
    assert t == make_terrain("stairs", rise_m=0.1, direction="down")
    text = capsys.readouterr().out
    assert "5 primitives" in text and "z -0.400" in text


def test_bad_assignments_raise() -> None:
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        cli_sim.parse_assignments(["rise_m"])
    args = _parse(["terrain", "curb", "--set", "rise=0.1"])
    with pytest.raises(ConfigError, match="valid keys"):
        args.func(args)


def test_config_sections_load_defaults_and_reject_unknown_keys() -> None:
    for cls in cli_sim.CONFIG_SECTIONS.values():
        assert from_mapping(cls, None) == cls()
        with pytest.raises(ConfigError, match="valid keys"):
            from_mapping(cls, {"no_such_key": 1})
