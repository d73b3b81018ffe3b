"""``footholds bench NAME [--json PATH]``: discovers ``benchmarks/bench_*.py``."""

from __future__ import annotations

import argparse
import importlib
import pathlib
import pkgutil
from types import ModuleType
from typing import Any

__all__ = ["register", "discover"]


def discover() -> dict[str, ModuleType]:
    """Benchmark modules by ``NAME``."""
    out = {}
    path = [str(pathlib.Path(__file__).parent)]
    for info in sorted(pkgutil.iter_modules(path), key=lambda i: i.name):
        if info.name.startswith("bench_"):
            mod = importlib.import_module(f"{__package__}.{info.name}")
            out[mod.NAME] = mod
    return out


def _run_one(mod: ModuleType, args: argparse.Namespace, json_path: str | None) -> None:
    report = mod.run(args)
    print(report.table())
    if json_path:
        report.write(json_path)
        print(f"wrote {json_path}")


def _cmd_all(args: argparse.Namespace) -> int:
    out_dir = pathlib.Path(args.json_dir)
    for name, mod in discover().items():
        parser = argparse.ArgumentParser()
        mod.add_arguments(parser)
        sub_args = parser.parse_args([])
        _run_one(mod, sub_args, str(out_dir / f"{name}.json"))
    return 0


def register(sub: Any) -> None:
    bench = sub.add_parser("bench", help="speed and quality benchmarks (JSON output)")
    bsub = bench.add_subparsers(dest="bench_name", metavar="NAME")
    for name, mod in discover().items():
        p = bsub.add_parser(name, help=mod.HELP)
        p.add_argument("--json", metavar="PATH", help="write results as JSON")
        mod.add_arguments(p)
        p.set_defaults(func=lambda a, m=mod: (_run_one(m, a, a.json), 0)[1])
    allp = bsub.add_parser("all", help="run every benchmark with default parameters")
    allp.add_argument("--json-dir", default="bench-results")
    allp.set_defaults(func=_cmd_all)
    bench.set_defaults(func=lambda a: (bench.print_help(), 2)[1])
