"""``footholds demo``: the mapping service and a controller client as two processes.

Spawns ``python -m mapping_service --source truth:stairs`` and
``python -m controller_client`` on free loopback ports, lets the client walk
for a few seconds and prints what it received (footholds per set, their
heights, latency percentiles). The two talk only over the wire: this module
starts them as subprocesses and imports neither's internals.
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


def run_demo(args: argparse.Namespace) -> int:
    """Run both processes; return the client's exit status."""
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
    p = sub.add_parser("demo", help="run the mapping service and a walking client on stairs")
    p.add_argument("--duration-s", type=float, default=5.0, help="walk duration (s)")
    p.add_argument("--terrain", default="stairs",
                   help="built-in terrain (flat, curb, stairs, stepping_stones, slope, random)")
    p.set_defaults(func=run_demo)
