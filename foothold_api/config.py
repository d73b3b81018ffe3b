"""One loader for every component's frozen configuration dataclass.

Each component owns a ``@dataclass(frozen=True)`` whose field names carry
units (``resolution_m``, ``max_depth_m``) and whose ``__post_init__``
validates ranges. This module turns plain mappings (from YAML, TOML or code)
into those dataclasses and rejects unknown keys with the list of valid ones,
so a misspelled key can never be silently ignored (a known defect of
elevation_mapping_cupy's YAML handling).

Examples
--------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class GridConfig:
...     resolution_m: float = 0.025
>>> from_mapping(GridConfig, {"resolution_m": 0.05})
GridConfig(resolution_m=0.05)
>>> from_mapping(GridConfig, {"resolution": 0.05})
Traceback (most recent call last):
...
foothold_api.errors.ConfigError: GridConfig: unknown key 'resolution'; valid keys: resolution_m
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tomllib
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from foothold_api.errors import ConfigError

__all__ = [
    "from_mapping",
    "to_dict",
    "load_file",
    "check_positive",
    "check_nonnegative",
    "check_range",
    "check_choice",
]

T = TypeVar("T")


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(owner: str, key: str, tp: Any, value: Any) -> Any:
    """Convert a plain value to the annotated field type, strictly."""
    origin = typing.get_origin(tp)
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{owner}.{key}: expected a mapping for {tp.__name__}")
        return from_mapping(tp, value)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(owner, key, arg, value)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{owner}.{key}: {value!r} matches none of {args}: {errors}")
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{owner}.{key}: {value!r} is not one of {list(choices)}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{owner}.{key}: expected a sequence, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(owner, key, args[0], v) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"{owner}.{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(owner, key, a, v) for a, v in zip(args, value, strict=True))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{owner}.{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{owner}.{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{owner}.{key}: expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{owner}.{key}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{owner}.{key}: expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], data: Mapping[str, Any] | None) -> T:
    """Build the frozen config dataclass ``cls`` from ``data``.

    Parameters
    ----------
    cls : dataclass type
        The component's configuration class.
    data : mapping or None
        Keys are field names; nested dataclass fields take nested mappings.
        Missing keys keep their defaults.

    Raises
    ------
    ConfigError
        On an unknown key (the message lists the valid keys), a value of the
        wrong type, or a value the dataclass's ``__post_init__`` rejects.
    """
    if not _is_dataclass_type(cls):
        raise TypeError(f"{cls!r} is not a dataclass type")
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        plural = "keys" if len(unknown) > 1 else "key"
        names = ", ".join(repr(u) for u in unknown)
        raise ConfigError(
            f"{cls.__name__}: unknown {plural} {names}; valid keys: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {k: _coerce(cls.__name__, k, hints[k], v) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from exc


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        return v

    out = conv(cfg)
    assert isinstance(out, dict)
    return out


def load_file(path: str | pathlib.Path) -> dict[str, Any]:
    """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file into a dict."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    text = p.read_text()
    if p.suffix == ".toml":
        try:
            data: Any = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: {exc}") from exc
    elif p.suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: {exc}") from exc
    else:
        raise ConfigError(f"{p}: unsupported config format {p.suffix!r}; use .yaml, .yml or .toml")
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping")
    return data


def check_positive(owner: str, name: str, value: float) -> None:
    """Raise ``ConfigError`` unless ``value`` is finite and > 0."""
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{owner}.{name} must be > 0, got {value!r}")


def check_nonnegative(owner: str, name: str, value: float) -> None:
    """Raise ``ConfigError`` unless ``value`` is finite and >= 0."""
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{owner}.{name} must be >= 0, got {value!r}")


def check_range(owner: str, name: str, value: float, lo: float, hi: float) -> None:
    """Raise ``ConfigError`` unless ``lo <= value <= hi``."""
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(f"{owner}.{name} must be in [{lo}, {hi}], got {value!r}")


def check_choice(owner: str, name: str, value: Any, choices: typing.Iterable[Any]) -> None:
    """Raise ``ConfigError`` unless ``value`` is one of ``choices`` (listed in the message)."""
    choices = list(choices)
    if value not in choices:
        raise ConfigError(f"{owner}.{name}: {value!r} is not one of {choices}")
