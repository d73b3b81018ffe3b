"""Entry point of the ``footholds`` command.

Subcommands are contributed by the packages: each package's ``cli`` module
and ``cli_*`` modules (one per subcommand family, so teams do not edit one
file) define ``register(subparsers)`` adding its subcommands (each sets
``func=callable(args) -> int``), and may define ``CONFIG_SECTIONS``, a
mapping from a configuration section name to the component's frozen config
dataclass. ``footholds config show [--config FILE]`` prints the effective
configuration of every section, after applying FILE (YAML or TOML, top-level
keys are section names; unknown sections and keys are rejected).
"""

from __future__ import annotations

import os

# Process entry point: idle OpenMP threads must sleep, not spin, on small shared
# CPUs (measured: 100 k points into the map took 187 ms instead of 4.7 ms with
# two spinning threads on 2 cores). Set before torch is imported; a value the
# user exported wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import importlib
import json
import logging
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import Any

from foothold_api.config import from_mapping, load_file, to_dict
from foothold_api.errors import ConfigError, FootholdsError

#: Packages whose ``cli`` / ``cli_*`` modules contribute subcommands, in help order.
PACKAGES = ("mapping_service", "controller_client", "sim", "datasets", "footholds_benchmarks")

log = logging.getLogger("footholds")


def _package_modules() -> list[ModuleType]:
    mods: list[ModuleType] = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names = sorted(
            info.name
            for info in pkgutil.iter_modules(pkg.__path__)
            if info.name == "cli" or info.name.startswith("cli_")
        )
        mods.extend(importlib.import_module(f"{pkg_name}.{n}") for n in names)
    return mods


def config_sections() -> dict[str, type]:
    """Every configuration section contributed by the packages."""
    sections: dict[str, type] = {}
    for mod in _package_modules():
        for key, cls in getattr(mod, "CONFIG_SECTIONS", {}).items():
            if key in sections:
                raise RuntimeError(f"config section {key!r} defined twice")
            sections[key] = cls
    return sections


def load_sections(path: str | None) -> dict[str, Any]:
    """Effective config objects of every section, with FILE applied if given."""
    sections = config_sections()
    data = load_file(path) if path else {}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(
            f"{path}: unknown section(s) {unknown}; valid sections: {sorted(sections)}"
        )
    return {name: from_mapping(cls, data.get(name)) for name, cls in sections.items()}


def load_command_sections(path: str | None, mine: dict[str, type]) -> dict[str, Any]:
    """A command's own config sections from FILE; other sections must be known ones.

    A misspelled section is an error, as in ``footholds config show``; the
    full section list is only collected when the file has foreign sections.
    """
    data = load_file(path) if path else {}
    foreign = set(data) - set(mine)
    if foreign:
        unknown = sorted(foreign - set(config_sections()))
        if unknown:
            raise ConfigError(f"{path}: unknown section(s) {unknown}; this command reads "
                              f"{sorted(mine)}")
    return {name: from_mapping(cls, data.get(name)) for name, cls in mine.items()}


def _cmd_config_show(args: argparse.Namespace) -> int:
    cfgs = load_sections(args.config)
    out = {name: to_dict(cfg) for name, cfg in cfgs.items()}
    if args.format == "json":
        print(json.dumps(out, indent=2, sort_keys=True))
    else:
        import yaml

        print(yaml.safe_dump(out, sort_keys=True), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from footholds import __version__

    parser = argparse.ArgumentParser(
        prog="footholds",
        description="Perceptive bipedal walking on constrained footholds (Acosta & Posa 2023).",
    )
    parser.add_argument("--version", action="version", version=f"footholds {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    cfg = sub.add_parser("config", help="configuration tools")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION")
    show = cfg_sub.add_parser("show", help="print the effective configuration")
    show.add_argument("--config", help="YAML or TOML file with overrides")
    show.add_argument("--format", choices=("yaml", "json"), default="yaml")
    show.set_defaults(func=_cmd_config_show)

    def _config_help(_args: argparse.Namespace) -> int:
        cfg.print_help()
        return 2

    cfg.set_defaults(func=_config_help)

    for mod in _package_modules():
        mod.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except FootholdsError as exc:
        print(f"footholds: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
