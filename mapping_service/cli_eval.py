"""``footholds eval DATASET... [--report DIR] [--json PATH]``: score the pipeline on recordings.

Each DATASET is a path any reader of :mod:`datasets` opens (rosbag2/MCAP,
ROS 1 bag, PCD/PLY folder) or ``builtin:NAME`` (a built-in recording,
generated once into the cache). Recordings run in parallel worker
processes (``--jobs``, default: one per recording up to the CPU count), each
with one torch thread so that they do not fight over the cores; one progress
bar per recording. The pipeline runs as fast as it can; its per-stage
latency is measured with the wall clock (``--latency-clock wall``) or with
the worker thread's CPU time (``thread``: excludes time the OS gave to other
processes, the fairer figure on a shared machine).

Output: the summary table on stdout, ``--report DIR`` (tables, plots,
pictures: :mod:`datasets.report`) and ``--json PATH`` (summary and every
frame).
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import pathlib
import queue as queue_mod
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

from foothold_api.config import from_mapping, load_file, to_dict
from mapping_service.pipeline import PipelineConfig

__all__ = ["register", "CONFIG_SECTIONS", "run_eval", "evaluate_many"]

#: Configuration section of the whole pipeline (``footholds config show``).
CONFIG_SECTIONS = {"pipeline": PipelineConfig}

log = logging.getLogger(__name__)


def _worker(spec: str, cfg_dict: dict[str, Any], max_frames: int | None, clock: str,
            progress_q: Any, log_level: int) -> Any:
    """Evaluate one recording in a worker process (module level: picklable)."""
    import torch

    from datasets.evaluate import evaluate_dataset

    torch.set_num_threads(1)
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = from_mapping(PipelineConfig, cfg_dict)
    timer = time.thread_time if clock == "thread" else time.perf_counter

    def progress(done: int, total: int | None) -> None:
        if progress_q is not None and (done % 5 == 0 or done == total):
            progress_q.put((spec, done, total))

    ev = evaluate_dataset(spec, config=cfg, max_frames=max_frames, progress=progress,
                          timer=timer)
    ev.summary["latency_clock"] = clock
    if progress_q is not None:
        progress_q.put((spec, len(ev.frames), len(ev.frames)))
    return ev


def evaluate_many(specs: list[str], config: PipelineConfig, *, jobs: int | None = None,
                  max_frames: int | None = None, clock: str = "wall",
                  show_progress: bool = True) -> list[Any]:
    """Evaluate several recordings in parallel processes; results in the order of ``specs``."""
    from tqdm import tqdm

    n_jobs = max(1, min(jobs or (os.cpu_count() or 1), len(specs)))
    ctx = mp.get_context("spawn")  # torch and fork do not mix
    level = logging.getLogger().getEffectiveLevel()
    with ctx.Manager() as manager:
        q = manager.Queue()
        bars = {s: tqdm(total=None, desc=s, position=i, leave=True, unit="frame",
                        disable=not show_progress, file=sys.stderr)
                for i, s in enumerate(specs)}
        with ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx) as pool:
            futs: list[Future[Any]] = [pool.submit(_worker, s, to_dict(config), max_frames,
                                                   clock, q, level) for s in specs]
            while not all(f.done() for f in futs):
                try:
                    spec, done, total = q.get(timeout=0.2)
                except queue_mod.Empty:
                    continue
                bar = bars[spec]
                if total is not None and bar.total != total:
                    bar.total = total
                bar.n = done
                bar.refresh()
            results = [f.result() for f in futs]
        for b in bars.values():
            b.close()
    return results


def run_eval(args: argparse.Namespace) -> int:
    """``footholds eval``: evaluate, print the summary, write the report and JSON."""
    from datasets.report import summary_json, summary_table, target_verdicts, write_report

    data = load_file(args.config) if args.config else {}
    cfg = from_mapping(PipelineConfig, data.get("pipeline"))
    t0 = time.perf_counter()
    evals = evaluate_many(args.dataset, cfg, jobs=args.jobs, max_frames=args.max_frames,
                          clock=args.latency_clock, show_progress=not args.no_progress)
    print(summary_table(evals), flush=True)
    missed = [v for v in target_verdicts(evals) if not v[4]]
    for name, key, op, val, _ in missed:
        print(f"eval: {name}: {key} = {evals[[e.name for e in evals].index(name)].summary[key]:.4g}"
              f" misses its target ({op} {val})")
    if not missed:
        print("eval: every target of issue 7 is met")
    if args.report:
        md = write_report(evals, args.report, pictures=not args.no_pictures)
        print(f"eval: report in {md.parent} (summary {md})")
    if args.json:
        p = pathlib.Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(summary_json(evals, frames=True), indent=1) + "\n",
                     encoding="utf-8")
        print(f"eval: JSON in {p}")
    print(f"eval: {sum(len(e.frames) for e in evals)} frames of {len(evals)} recordings in "
          f"{time.perf_counter() - t0:.1f} s (latency clock: {args.latency_clock})", flush=True)
    return 1 if (missed and args.fail_on_target) else 0


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``footholds eval`` (shared with ``footholds demo``)."""
    p.add_argument("--report", metavar="DIR", help="write tables, plots and pictures here")
    p.add_argument("--json", metavar="PATH", help="write the summary and every frame as JSON")
    p.add_argument("--config", help="YAML/TOML file with a 'pipeline' section")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes (default: one per recording, at most the CPUs)")
    p.add_argument("--max-frames", type=int, default=None, help="stop each recording early")
    p.add_argument("--latency-clock", choices=("wall", "thread"), default="wall",
                   help="wall clock, or the worker thread's CPU time (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-pictures", action="store_true", help="report without PNG pictures")
    p.add_argument("--fail-on-target", action="store_true",
                   help="exit with status 1 when a target of issue 7 is missed")


def register(sub: Any) -> None:
    """Add ``eval`` to the ``footholds`` command."""
    p = sub.add_parser("eval", help="score the mapping pipeline on recordings with ground truth")
    p.add_argument("dataset", nargs="+",
                   help="recording path or builtin:NAME (curb, stairs, stepping_stones, ...)")
    add_eval_arguments(p)
    p.set_defaults(func=run_eval)
