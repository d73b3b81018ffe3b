"""``footholds demo`` (``make demo``): score the pipeline on the built-in recordings, then walk.

1. **Evaluation** (the main job): the built-in recordings ``curb``,
   ``stairs`` and ``stepping_stones`` (camera noise and estimator drift on)
   are generated once into the cache (``$FOOTHOLDS_CACHE``), ``footholds
   eval`` runs on them in parallel processes, and the summary table, the
   targets of issue 7 and the report folder (``--report``, default
   ``reports/demo``) are printed.
2. **Walk**: ``python -m mapping_service --source truth:stairs`` and
   ``python -m controller_client`` as two processes on free loopback ports;
   the client walks for ``--duration-s`` and prints what it received
   (footholds per set, their heights, latency percentiles). The two talk
   only over the wire: this module starts them as subprocesses.

``--eval-only`` and ``--walk-only`` run one part.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from typing import Any

from foothold_api.transport import free_base_port

__all__ = ["register", "run_demo"]

#: Extra seconds the service outlives the client's walk (start-up of the client).
_SERVICE_MARGIN_S = 30.0


#: The recordings the demo scores (issue 7: curb, stairs, stepping stones).
DEMO_RECORDINGS = ("curb", "stairs", "stepping_stones")


def run_demo(args: argparse.Namespace) -> int:
    """Evaluation, then the walk (see the module docstring); non-zero if a part failed."""
    rc = 0
    if not args.walk_only:
        rc = _run_evaluation(args)
    if not args.eval_only:
        rc = rc or _run_walk(args)
    return rc


def _run_evaluation(args: argparse.Namespace) -> int:
    import time

    from datasets.builtin import builtin_recording
    from datasets.report import summary_table, target_verdicts, write_report
    from mapping_service.cli_eval import evaluate_many
    from mapping_service.pipeline import PipelineConfig

    t0 = time.perf_counter()
    for name in DEMO_RECORDINGS:
        print(f"demo: recording {name}: {builtin_recording(name)}", flush=True)
    evals = evaluate_many([f"builtin:{n}" for n in DEMO_RECORDINGS], PipelineConfig(),
                          jobs=args.jobs, clock=args.latency_clock,
                          show_progress=not args.no_progress)
    print("\ndemo: foothold quality on the built-in recordings (heights and jitter in cm, "
          "latency in ms)")
    print(summary_table(evals), flush=True)
    for name, key, op, val, ok in target_verdicts(evals):
        if not ok:
            v = next(e.summary[key] for e in evals if e.name == name)
            print(f"demo: {name}: {key} = {v:.4g} misses its target ({op} {val})")
    md = write_report(evals, args.report)
    print(f"demo: report in {md.parent.resolve()} (open {md.name}); latency clock "
          f"{args.latency_clock}; {time.perf_counter() - t0:.0f} s\n", flush=True)
    return 0


def _run_walk(args: argparse.Namespace) -> int:
    """Run the service and the client; return the client's exit status."""
    port = free_base_port()
    base = f"tcp://127.0.0.1:{port}"
    service_cmd = [sys.executable, "-m", "mapping_service", "--source", f"truth:{args.terrain}",
                   "--bind", base, "--duration-s", str(args.duration_s + _SERVICE_MARGIN_S)]
    client_cmd = [sys.executable, "-m", "controller_client", "--connect", base,
                  "--duration-s", str(args.duration_s), "--wait-s", "20"]
    print(f"demo: service  $ python {' '.join(service_cmd[1:])}", flush=True)
    service = subprocess.Popen(service_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    try:
        print(f"demo: client   $ python {' '.join(client_cmd[1:])}", flush=True)
        client = subprocess.run(client_cmd, capture_output=True, text=True,
                                timeout=args.duration_s + 60.0)
        print(client.stdout, end="")
        if client.stderr:
            print(client.stderr, end="", file=sys.stderr)
    finally:
        service.terminate()
        try:
            out, _ = service.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            service.kill()
            out, _ = service.communicate()
    print("".join(f"demo: service: {line}\n" for line in out.splitlines()), end="")
    return client.returncode


def register(sub: Any) -> None:
    """Add ``demo`` to the ``footholds`` command."""
    p = sub.add_parser("demo", help="score the pipeline on the built-in recordings, then run "
                                    "the service and a walking client on stairs")
    p.add_argument("--duration-s", type=float, default=5.0, help="walk duration (s)")
    p.add_argument("--report", default="reports/demo",
                   help="evaluation report folder (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=None, help="evaluation worker processes")
    p.add_argument("--latency-clock", choices=("wall", "thread"), default="thread",
                   help="latency clock of the evaluation (see footholds eval; default "
                        "%(default)s: the pipeline's own CPU time, not the neighbours')")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    part = p.add_mutually_exclusive_group()
    part.add_argument("--eval-only", action="store_true", help="only the evaluation")
    part.add_argument("--walk-only", action="store_true", help="only the two-process walk")
    p.add_argument("--terrain", default="stairs",
                   help="built-in terrain (flat, curb, stairs, stepping_stones, slope, random)")
    p.set_defaults(func=run_demo)
