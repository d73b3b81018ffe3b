"""Shared helpers for every benchmark: statistics, machine info, JSON shape, table.

Every benchmark module in this package is named ``bench_<name>.py`` and
defines::

    NAME = "<name>"
    HELP = "one line"
    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> BenchReport: ...

``footholds bench <name> [--json PATH]`` runs it, prints the table and writes
the JSON shape of ``ARCHITECTURE.md``::

    {"benchmark", "footholds_version", "machine", "params", "results", "ratios"}

where each result is either a statistic row (``n, median, p90, p99, max``)
or a scalar row (``value``).
"""

from __future__ import annotations

import json
import os
import pathlib
import platform
import resource
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["BenchReport", "THREAD_RUSAGE", "stats", "machine_info", "steal_ticks", "time_calls",
           "versions"]

#: ``getrusage`` of the calling thread where the platform has it (Linux), else the process.
THREAD_RUSAGE = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)


def stats(samples: Iterable[float]) -> dict[str, float | int]:
    """n, median, p90, p99 and max of ``samples`` (NaN-free, non-empty)."""
    a = np.asarray(list(samples), dtype=np.float64)
    if a.size == 0:
        raise ValueError("stats: no samples")
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def steal_ticks() -> int:
    """Host steal time of all CPUs so far, in ``/proc/stat`` ticks (-1 where unavailable)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return -1
    return int(fields[8]) if len(fields) > 8 and fields[0] == "cpu" else -1


def time_calls(fn: Callable[[], Any], n: int, warmup: int = 3) -> list[float]:
    """Wall time of ``n`` calls of ``fn`` in milliseconds (after ``warmup`` calls)."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def versions(*modules: str) -> dict[str, str]:
    """Installed versions of the named distributions/modules (missing ones omitted)."""
    import importlib.metadata as md

    out = {}
    for m in modules:
        try:
            out[m] = md.version(m)
        except md.PackageNotFoundError:
            continue
    return out


def machine_info() -> dict[str, Any]:
    """Machine facts recorded with every result."""
    info: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "numpy": np.__version__,
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["cuda_device"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


@dataclass
class BenchReport:
    """Results of one benchmark run, in the project-wide JSON shape."""

    benchmark: str
    params: dict[str, Any] = field(default_factory=dict)
    results: list[dict[str, Any]] = field(default_factory=list)
    ratios: list[dict[str, Any]] = field(default_factory=list)

    def add_stats(
        self,
        case: Mapping[str, Any],
        method: str,
        metric: str,
        unit: str,
        samples: Iterable[float],
    ) -> dict[str, Any]:
        """Add a statistics row computed from ``samples``; returns it."""
        row: dict[str, Any] = {"case": dict(case), "method": method, "metric": metric, "unit": unit}
        row.update(stats(samples))
        self.results.append(row)
        return row

    def add_value(
        self, case: Mapping[str, Any], method: str, metric: str, unit: str, value: float
    ) -> dict[str, Any]:
        """Add a scalar row."""
        row = {"case": dict(case), "method": method, "metric": metric, "unit": unit,
               "value": float(value)}
        self.results.append(row)
        return row

    def add_ratio(self, case: Mapping[str, Any], name: str, value: float) -> None:
        """Add a ratio (anchor / footholds unless the name says otherwise)."""
        self.ratios.append({"case": dict(case), "name": name, "value": float(value)})

    def to_json(self) -> dict[str, Any]:
        from footholds import __version__

        return {
            "benchmark": self.benchmark,
            "footholds_version": __version__,
            "machine": machine_info(),
            "params": self.params,
            "results": self.results,
            "ratios": self.ratios,
        }

    def write(self, path: str | os.PathLike[str]) -> None:
        p = pathlib.Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_json(), indent=2) + "\n")

    def table(self) -> str:
        """Human-readable table of every row and ratio."""
        lines = [f"benchmark: {self.benchmark}"]
        hdr = f"{'case':<34} {'method':<12} {'metric':<28} {'unit':<5} {'median':>10} " \
              f"{'p99':>10} {'max':>10}"
        lines.append(hdr)
        lines.append("-" * len(hdr))
        for r in self.results:
            case = ",".join(f"{k}={v}" for k, v in r["case"].items())
            if "value" in r:
                lines.append(f"{case:<34} {r['method']:<12} {r['metric']:<28} {r['unit']:<5} "
                             f"{_fmt(r['value']):>10}")
            else:
                lines.append(f"{case:<34} {r['method']:<12} {r['metric']:<28} {r['unit']:<5} "
                             f"{_fmt(r['median']):>10} {_fmt(r['p99']):>10} {_fmt(r['max']):>10}")
        if self.ratios:
            lines.append("ratios:")
            for q in self.ratios:
                case = ",".join(f"{k}={v}" for k, v in q["case"].items())
                lines.append(f"  {case:<32} {q['name']:<52} {_fmt(q['value']):>10}")
        return "\n".join(lines)


def _fmt(x: float) -> str:
    if x == 0 or 1e-3 <= abs(x) < 1e5:
        return f"{x:.4g}"
    return f"{x:.3e}"
