"""``footholds bench mpfc``: MPFC MIQP solve time vs number of footholds.

For 1, 3, 5, 7, 10 and 15 footholds, seeded random instances (stepping
stones and stairs around the walking path, random ALIP state near the
reference, random time left in the stance, velocity and yaw) are solved by
the project's branch-and-bound (``controller_client.mpfc``) and, in the same
run, by Gurobi (one reused model, 1 thread, solver time only) and by SCIP
through cvxpy (fewer instances; skipped when absent). Reported: median, p90,
p99 and max solve time, QPs per solve, the largest relative cost difference
to Gurobi, the Gurobi/footholds ratios, and a PNG of solve time against the
number of footholds (like the paper's solve-time figure) next to the JSON.

The project's time is the whole ``MPFC.solve`` call (frame change, pruning,
condensing, search); Gurobi's is ``Model.optimize`` alone (its model updates
are excluded), which favours Gurobi. Wall time suffers from preemption on a
shared machine, so CPU time of the process (``time.process_time``, all
threads) is reported beside it for both.

Each of the project's solves runs right after a Gurobi solve of the previous
instance (and the instance's generation), so its code and data start cold in
the caches. The same instances are then solved again back to back by a fresh
``MPFC`` (``solve_time_back_to_back``: the same cold data per instance, warm
code), which separates the cache effect from the solver's own work; each is
repeated ``REPEATS`` times and the least of them (``solve_time_least_of_3``)
is the instance's own cost, so the maximum of that over the instances is
the slowest instance free of preemption and of time stolen from the
virtual machine (which shows up even in the thread's CPU time).
Before the timed solves of each count, ``WARM_UP`` instances from their own
seed stream are solved untimed by each ``MPFC`` (it is set up once and then
solves every tick; this keeps one-off first-call costs out of the maxima).
Garbage-collector runs are recorded with ``gc.callbacks``: the number of our
solves during which the collector ran, the longest collection, and the
largest solve time among the solves it did not touch (``max_without_gc``),
so a maximum can be attributed to the collector, to preemption (wall far
above CPU) or to the solve itself.

Telling the solver's own slow cases from the machine's: around every timed
solve the thread's CPU time (``time.thread_time``) and its resource usage
(``getrusage(RUSAGE_THREAD)``: minor page faults, voluntary and involuntary
context switches) are recorded, and the host's steal time (``/proc/stat``,
10 ms ticks, both CPUs) over the instance's generation and solve. After the
back-to-back pass, the ``OUTLIERS`` slowest instances of the after-Gurobi
series and of the back-to-back series are each solved ``OUTLIER_REPEATS``
more times back to back: an instance that is slow again every time (the
median of the repeats at least half its outlying time) is the solver's own
("algorithmic": many QPs); one that is fast when repeated was slowed by the
machine (preemption, time stolen from the virtual CPU, caches). The JSON
holds each of these instances (``params.outliers``) and, per count, the
number of each kind, the slowest instance by the median of its repeats
(``slowest_repeat_median``), the solves with an involuntary context switch
or with page faults, and the steal ticks seen during the timed solves.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import pathlib
import resource
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from controller_client.mpfc import MPFC, MPFCParams
from controller_client.mpfc_backends import Instance, random_instance

from .common import THREAD_RUSAGE, BenchReport, steal_ticks, versions

NAME = "mpfc"
HELP = "MPFC MIQP solve time vs number of footholds (branch-and-bound vs Gurobi, SCIP)"

__all__ = ["NAME", "HELP", "add_arguments", "run"]

log = logging.getLogger(__name__)

FOOTHOLD_COUNTS = (1, 3, 5, 7, 10, 15)
#: Back-to-back repeats per instance (see the module docstring).
REPEATS = 3
#: Untimed solves before the timed ones at each count (see the module docstring).
WARM_UP = 5
#: Slowest instances of each series examined by repeating them (see the module docstring).
OUTLIERS = 5
#: Back-to-back repeats of each examined outlier.
OUTLIER_REPEATS = 20


def _usage() -> tuple[int, int, int, int]:
    """(minor faults, major faults, voluntary, involuntary context switches) of this thread."""
    r = resource.getrusage(THREAD_RUSAGE)
    return r.ru_minflt, r.ru_majflt, r.ru_nvcsw, r.ru_nivcsw


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--instances", type=int, default=200,
                        help="instances per foothold count (default 200)")
    parser.add_argument("--scip-instances", type=int, default=10,
                        help="instances per count solved by SCIP through cvxpy (default 10)")
    parser.add_argument("--counts", type=int, nargs="+", default=list(FOOTHOLD_COUNTS),
                        help="foothold counts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-gurobi", action="store_true", help="skip the Gurobi anchor")
    parser.add_argument("--png", default=None,
                        help="figure path (default: next to --json, else mpfc_solve_time.png)")


def _plot(path: pathlib.Path, counts: Sequence[int], series: dict[str, dict[int, np.ndarray]],
          ) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    colors = {"footholds": "tab:green", "gurobi": "tab:blue", "scip": "tab:red"}
    for name, data in series.items():
        xs = [c for c in counts if c in data and len(data[c])]
        if not xs:
            continue
        col = colors.get(name, "k")
        med = [np.median(data[c]) for c in xs]
        mn = [np.min(data[c]) for c in xs]
        p90 = [np.percentile(data[c], 90) for c in xs]
        mx = [np.max(data[c]) for c in xs]
        ax.plot(xs, med, "-o", color=col, label=f"{name} median")
        ax.plot(xs, p90, "--", color=col, label=f"{name} p90")
        ax.plot(xs, mx, ":", color=col, label=f"{name} max")
        ax.fill_between(xs, mn, mx, color=col, alpha=0.12)
    ax.set_yscale("log")
    ax.set_xlabel("number of footholds")
    ax.set_ylabel("solve time (ms)")
    ax.set_title("MPFC MIQP solve time (N=3, K=10)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _warm_up(mpfc: MPFC, rng: np.random.Generator, nf: int, n: int = WARM_UP) -> None:
    """Solve ``n`` instances that are not timed, then forget them."""
    for _ in range(n):
        inst = random_instance(rng, mpfc, nf)
        mpfc.reset()
        mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds, inst.v_des,
                   inst.t_remaining_s, yaw_rad=inst.yaw_rad)
    mpfc.reset()


def _examine_outliers(mpfc: MPFC, instances: Sequence[Instance], times: Sequence[float],
                      b2b: Sequence[float], least: Sequence[float], qps: Sequence[int],
                      cpu: Sequence[float], thread_cpu: Sequence[float],
                      usage: Sequence[tuple[int, ...]], b2b_switches: Sequence[int],
                      ) -> list[dict[str, Any]]:
    """Repeat the slowest instances of both series back to back and say whose time it was.

    An instance is "algorithmic" when the median of its ``OUTLIER_REPEATS``
    repeats is at least half of its outlying time (it is slow every time),
    otherwise "machine" (see the module docstring).
    """
    picked: dict[int, str] = {}
    for series, name in ((times, "after_gurobi"), (b2b, "back_to_back")):
        for i in np.argsort(series)[::-1][:OUTLIERS].tolist():
            picked[i] = "both" if i in picked else name
    out = []
    for i, which in picked.items():
        inst = instances[i]
        reps = []
        for _ in range(OUTLIER_REPEATS):
            mpfc.reset()
            sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                             inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad)
            reps.append(sol.solve_time_s * 1e3)
        outlying = times[i] if which == "after_gurobi" else (
            b2b[i] if which == "back_to_back" else max(times[i], b2b[i]))
        med = float(np.median(reps))
        minflt, majflt, nvcsw, nivcsw, steal = usage[i]
        out.append({
            "instance": i, "series": which, "qps": int(qps[i]),
            "after_gurobi_ms": times[i], "cpu_ms": cpu[i], "thread_cpu_ms": thread_cpu[i],
            "back_to_back_ms": b2b[i], "least_of_3_ms": least[i],
            "repeat_min_ms": float(np.min(reps)), "repeat_median_ms": med,
            "repeat_max_ms": float(np.max(reps)),
            "minor_faults": minflt, "major_faults": majflt, "voluntary_switches": nvcsw,
            "involuntary_switches": nivcsw, "steal_ticks": steal,
            "back_to_back_involuntary_switches": int(b2b_switches[i]),
            "verdict": "algorithmic" if med >= 0.5 * outlying else "machine",
        })
    return out


def run(args: argparse.Namespace) -> BenchReport:
    from controller_client.mpfc_backends import (
        GurobiMPFC,
        cvxpy_solver_available,
        gurobi_available,
        solve_cvxpy,
    )

    params = MPFCParams()
    counts = list(args.counts)
    use_gurobi = not args.no_gurobi and gurobi_available()
    use_scip = args.scip_instances > 0 and cvxpy_solver_available("SCIP")
    report = BenchReport(
        benchmark=NAME,
        params={
            "instances": args.instances, "scip_instances": args.scip_instances if use_scip else 0,
            "counts": counts, "seed": args.seed, "n_modes": params.n_modes,
            "n_knots": params.n_knots, "gurobi": use_gurobi, "scip": use_scip,
            "gurobi_settings": "1 thread, presolve off, MIPGap 1e-9, model reused",
            "versions": versions("daqp", "gurobipy", "cvxpy", "numpy", "scipy"),
            "timing": "footholds solve_time: whole MPFC.solve call (frame change, pruning, "
                      "condensing, search), each right after a Gurobi solve; "
                      "solve_time_back_to_back: the same instances again without Gurobi in "
                      "between; footholds search_time: the branch-and-bound part; "
                      "gurobi/scip: the solver call only (model updates excluded)",
        },
    )
    grb = GurobiMPFC(max(counts), params.n_modes, params.n_knots) if use_gurobi else None
    series: dict[str, dict[int, np.ndarray]] = {"footholds": {}, "gurobi": {}, "scip": {}}
    gc_events: list[float] = []  # collector pause lengths (s) during the current solve
    gc_start = [0.0]

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            gc_start[0] = time.perf_counter()
        else:
            gc_events.append(time.perf_counter() - gc_start[0])

    report.params["load_average_start"] = list(os.getloadavg())
    gc.callbacks.append(on_gc)
    try:
        for nf in counts:
            rng = np.random.default_rng([args.seed, nf])
            mpfc = MPFC(params)
            # Untimed warm-up solves (their own seed stream): the MPFC is set up once and
            # then solves every tick, so lazily built structures and first-call costs of
            # the process are not charged to the first timed instances.
            _warm_up(mpfc, np.random.default_rng([args.seed, nf, 1]), nf)
            times, search, qps, g_times, diffs, s_times, s_diffs = [], [], [], [], [], [], []
            cpu, g_cpu, thread_cpu = [], [], []
            usage: list[tuple[int, ...]] = []  # per solve: minflt, majflt, nvcsw, nivcsw, steal
            gc_hit: list[bool] = []
            gc_pauses: list[float] = []
            instances = []
            n_infeasible = 0
            for it in range(args.instances):
                steal0 = steal_ticks()
                inst = random_instance(rng, mpfc, nf)
                instances.append(inst)
                mpfc.reset()  # independent instances: no warm start between them
                gc_events.clear()
                u0 = _usage()
                c0, th0 = time.process_time(), time.thread_time()
                sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                                 inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad)
                th1, c1 = time.thread_time(), time.process_time()
                u1 = _usage()
                steal1 = steal_ticks()
                cpu.append((c1 - c0) * 1e3)
                thread_cpu.append((th1 - th0) * 1e3)
                usage.append((*(b - a for a, b in zip(u0, u1, strict=True)),
                              steal1 - steal0 if min(steal0, steal1) >= 0 else -1))
                gc_hit.append(bool(gc_events))
                gc_pauses.extend(gc_events)
                times.append(sol.solve_time_s * 1e3)
                search.append(sol.search_time_s * 1e3)
                qps.append(sol.qp_count)
                n_infeasible += not sol
                prob = sol.problem
                assert prob is not None
                if grb is not None:
                    g = grb.solve(prob)
                    g_times.append(g.solve_time_s * 1e3)
                    g_cpu.append(g.cpu_time_s * 1e3)
                    if g.feasible and sol:
                        diffs.append(abs(sol.cost - g.cost) / max(1.0, abs(g.cost)))
                    elif g.feasible != bool(sol):
                        log.warning("feasibility disagrees with Gurobi (instance %d)", it)
                        diffs.append(float("inf"))
                if use_scip and it < args.scip_instances:
                    sres = solve_cvxpy(prob, "SCIP")
                    s_times.append(sres.solve_time_s * 1e3)
                    if sres.feasible and sol:
                        s_diffs.append(abs(sol.cost - sres.cost) / max(1.0, abs(sres.cost)))
            # The same instances again, back to back (no Gurobi solve in between), each
            # REPEATS times in a row; the first solve of each is the back-to-back time, the
            # least of them the instance's own cost without outside interference.
            again = MPFC(params)
            _warm_up(again, np.random.default_rng([args.seed, nf, 1]), nf)
            b2b, least, b2b_switches = [], [], []
            for inst in instances:
                runs = []
                for r in range(REPEATS):
                    again.reset()
                    u0 = _usage()
                    sol = again.solve(inst.x0, inst.stance_foot, inst.stance_side,
                                      inst.footholds, inst.v_des, inst.t_remaining_s,
                                      yaw_rad=inst.yaw_rad)
                    if r == 0:
                        b2b_switches.append(_usage()[3] - u0[3])
                    runs.append(sol.solve_time_s * 1e3)
                b2b.append(runs[0])
                least.append(min(runs))
            case = {"footholds": nf}
            outliers = _examine_outliers(again, instances, times, b2b, least, qps, cpu,
                                         thread_cpu, usage, b2b_switches)
            # The largest times among the solves that were not preempted (no involuntary
            # context switch of the thread during the solve).
            calm = [t for t, u in zip(times, usage, strict=True) if u[3] == 0]
            if calm:
                report.add_value(case, "footholds", "max_without_involuntary_switch", "ms",
                                 max(calm))
            calm = [t for t, n in zip(b2b, b2b_switches, strict=True) if n == 0]
            if calm:
                report.add_value(case, "footholds",
                                 "back_to_back_max_without_involuntary_switch", "ms", max(calm))
            report.add_value(case, "footholds", "back_to_back_with_involuntary_switch", "1",
                             sum(n > 0 for n in b2b_switches))
            report.params.setdefault("outliers", {})[str(nf)] = outliers
            n_alg = sum(o["verdict"] == "algorithmic" for o in outliers)
            report.add_value(case, "footholds", "outliers_algorithmic", "1", n_alg)
            report.add_value(case, "footholds", "outliers_machine", "1", len(outliers) - n_alg)
            slowest = max(outliers, key=lambda o: o["repeat_median_ms"])
            report.add_value(case, "footholds", "slowest_repeat_median", "ms",
                             slowest["repeat_median_ms"])
            report.add_value(case, "footholds", "slowest_repeat_median_instance", "1",
                             slowest["instance"])
            report.add_value(case, "footholds", "slowest_repeat_median_qps", "1", slowest["qps"])
            report.add_stats(case, "footholds", "thread_cpu_time", "ms", thread_cpu)
            report.add_value(case, "footholds", "after_gurobi_with_involuntary_switch", "1",
                             sum(u[3] > 0 for u in usage))
            report.add_value(case, "footholds", "solves_with_page_faults", "1",
                             sum(u[0] + u[1] > 0 for u in usage))
            report.add_value(case, "footholds", "steal_ticks_during_solves", "1",
                             sum(max(u[4], 0) for u in usage))
            report.add_stats(case, "footholds", "solve_time", "ms", times)
            report.add_stats(case, "footholds", "search_time", "ms", search)
            report.add_stats(case, "footholds", "cpu_time", "ms", cpu)
            report.add_stats(case, "footholds", "solve_time_back_to_back", "ms", b2b)
            report.add_stats(case, "footholds", f"solve_time_least_of_{REPEATS}", "ms", least)
            # The instance's own slowest solve: which one, and how many QPs it needed.
            worst = int(np.argmax(least))
            report.add_value(case, "footholds", "slowest_least_of_3_instance", "1", worst)
            report.add_value(case, "footholds", "slowest_least_of_3_qps", "1", qps[worst])
            report.add_value(case, "footholds", "solves_with_gc", "1", int(sum(gc_hit)))
            report.add_value(case, "footholds", "longest_gc_pause", "ms",
                             max(gc_pauses, default=0.0) * 1e3)
            clean = [t for t, hit in zip(times, gc_hit, strict=True) if not hit]
            if clean:
                report.add_value(case, "footholds", "max_without_gc", "ms", max(clean))
            report.add_stats(case, "footholds", "qps_per_solve", "1", qps)
            report.add_value(case, "footholds", "mean_qps_per_solve", "1", float(np.mean(qps)))
            report.add_value(case, "footholds", "infeasible_instances", "1", n_infeasible)
            series["footholds"][nf] = np.asarray(times)
            if g_times:
                report.add_stats(case, "gurobi", "solve_time", "ms", g_times)
                report.add_stats(case, "gurobi", "cpu_time", "ms", g_cpu)
                series["gurobi"][nf] = np.asarray(g_times)
                if diffs:
                    report.add_value(case, "footholds", "rel_cost_diff_vs_gurobi", "1",
                                     max(diffs))
                report.add_ratio(case, "gurobi/footholds median solve_time",
                                 np.median(g_times) / np.median(times))
                report.add_ratio(case, "gurobi/footholds max solve_time",
                                 np.max(g_times) / np.max(times))
                report.add_ratio(case, "gurobi/footholds median cpu_time",
                                 np.median(g_cpu) / max(np.median(cpu), 1e-9))
            if s_times:
                report.add_stats(case, "scip", "solve_time", "ms", s_times)
                series["scip"][nf] = np.asarray(s_times)
                if s_diffs:
                    report.add_value(case, "footholds", "rel_cost_diff_vs_scip", "1",
                                     max(s_diffs))
                report.add_ratio(case, "scip/footholds median solve_time",
                                 np.median(s_times) / np.median(times))
            log.info("footholds=%d done", nf)
    finally:
        report.params["load_average_end"] = list(os.getloadavg())
        gc.callbacks.remove(on_gc)
        if grb is not None:
            grb.close()
    if args.png:
        png = pathlib.Path(args.png)
    elif getattr(args, "json", None):
        png = pathlib.Path(args.json).with_suffix(".png")
    else:
        png = pathlib.Path("mpfc_solve_time.png")
    png.parent.mkdir(parents=True, exist_ok=True)
    _plot(png, counts, series)
    report.params["figure"] = str(png)
    return report
