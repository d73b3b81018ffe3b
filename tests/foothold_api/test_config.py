"""The shared config loader: unknown keys, types, nesting, files."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Literal

import pytest

from foothold_api.config import check_positive, from_mapping, load_file, to_dict
from foothold_api.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Inner:
    sigma_m: float = 0.01
    mode: Literal["a", "b"] = "a"


@dataclasses.dataclass(frozen=True)
class Outer:
    resolution_m: float = 0.025
    cells: int = 160
    enabled: bool = True
    box_m: tuple[float, float] = (0.1, 0.2)
    inner: Inner = dataclasses.field(default_factory=Inner)
    device: str | None = None

    def __post_init__(self) -> None:
        check_positive("Outer", "resolution_m", self.resolution_m)


def test_defaults_and_overrides() -> None:
    cfg = from_mapping(Outer, {"resolution_m": 0.05, "inner": {"mode": "b"}, "box_m": [1, 2]})
    assert cfg.resolution_m == 0.05
    assert cfg.inner == Inner(sigma_m=0.01, mode="b")
    assert cfg.box_m == (1.0, 2.0)
    assert cfg.cells == 160
    assert to_dict(cfg)["inner"] == {"sigma_m": 0.01, "mode": "b"}


def test_unknown_key_lists_valid_keys() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'resolution'.*valid keys: box_m, cells"):
        from_mapping(Outer, {"resolution": 0.05})
    with pytest.raises(ConfigError, match=r"Inner: unknown key 'sigma'"):
        from_mapping(Outer, {"inner": {"sigma": 1.0}})


@pytest.mark.parametrize(
    "data, match",
    [
        ({"cells": 1.5}, "expected an integer"),
        ({"cells": True}, "expected an integer"),
        ({"enabled": 1}, "expected true/false"),
        ({"resolution_m": "x"}, "expected a number"),
        ({"resolution_m": float("nan")}, "must be finite"),
        ({"resolution_m": -1.0}, "must be > 0"),
        ({"inner": {"mode": "c"}}, "not one of"),
        ({"box_m": [1.0]}, "expected 2 values"),
        ({"inner": 3}, "expected a mapping"),
    ],
)
def test_bad_values_rejected(data: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        from_mapping(Outer, data)


def test_load_yaml_and_toml(tmp_path: pathlib.Path) -> None:
    y = tmp_path / "c.yaml"
    y.write_text("resolution_m: 0.04\ninner:\n  sigma_m: 0.02\n")
    t = tmp_path / "c.toml"
    t.write_text("resolution_m = 0.04\n[inner]\nsigma_m = 0.02\n")
    assert from_mapping(Outer, load_file(y)) == from_mapping(Outer, load_file(t))
    txt = tmp_path / "c.txt"
    txt.write_text("x")
    with pytest.raises(ConfigError, match="unsupported config format"):
        load_file(txt)
    with pytest.raises(ConfigError, match="not found"):
        load_file(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_file(bad)
