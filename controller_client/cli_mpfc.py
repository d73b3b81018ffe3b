"""``footholds mpfc``: solve seeded MPFC instances and print the plans.

``footholds mpfc solve --footholds 10 --count 5 [--config FILE] [--json]``
draws seeded random stepping-stone / stair terrains
(``controller_client.mpfc_backends.random_instance``), solves each with the
project's branch-and-bound and prints the chosen footholds, next footstep,
cost, QP count and solve time. The ``mpfc`` configuration section is
``MPFCParams`` (``footholds config show`` lists it).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from controller_client.mpfc import MPFC, MPFCParams
from foothold_api.config import from_mapping, load_file

__all__ = ["register", "CONFIG_SECTIONS"]

CONFIG_SECTIONS: dict[str, type] = {"mpfc": MPFCParams}


def _cmd_solve(args: argparse.Namespace) -> int:
    from controller_client.mpfc_backends import random_instance

    data = load_file(args.config).get("mpfc") if args.config else None
    params = from_mapping(MPFCParams, data)
    mpfc = MPFC(params)
    rng = np.random.default_rng(args.seed)
    rows: list[dict[str, Any]] = []
    for k in range(args.count):
        inst = random_instance(rng, mpfc, args.footholds)
        mpfc.reset()
        sol = mpfc.solve(inst.x0, inst.stance_foot, inst.stance_side, inst.footholds,
                         inst.v_des, inst.t_remaining_s, yaw_rad=inst.yaw_rad)
        row: dict[str, Any] = {
            "instance": k, "status": sol.status.value, "reason": sol.reason,
            "stance_side": inst.stance_side, "footholds_used": sol.n_footholds_used,
            "qp_count": sol.qp_count, "solve_time_ms": round(sol.solve_time_s * 1e3, 3),
        }
        if sol:
            row.update(cost=sol.cost, chosen_foothold_ids=list(sol.chosen_foothold_ids),
                       next_footstep_world=np.round(sol.next_footstep_world, 4).tolist(),
                       ankle_torque_now_nm=round(sol.ankle_torque_now_nm, 4))
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            extra = (f"cost={r['cost']:.4g} footholds={r['chosen_foothold_ids']} "
                     f"next={r['next_footstep_world']}" if "cost" in r else r["reason"])
            print(f"#{r['instance']:<3} {r['status']:<10} {r['stance_side']:<5} "
                  f"qps={r['qp_count']:<3} {r['solve_time_ms']:>7.3f} ms  {extra}")
    return 0


def register(sub: Any) -> None:
    """Add the ``mpfc`` subcommand family."""
    p = sub.add_parser("mpfc", help="ALIP MPFC footstep controller tools")
    psub = p.add_subparsers(dest="mpfc_command", metavar="ACTION")
    s = psub.add_parser("solve", help="solve seeded random terrains and print the plans")
    s.add_argument("--footholds", type=int, default=10, help="footholds per terrain")
    s.add_argument("--count", type=int, default=5, help="number of instances")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--config", help="YAML/TOML file; its 'mpfc' section overrides MPFCParams")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=_cmd_solve)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
