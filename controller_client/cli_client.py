"""``footholds client``: the demo controller client (also ``python -m controller_client``).

Sends ``RobotState`` at 100 Hz along a straight walk to a mapping service,
receives its ``FootholdSet``s and prints a summary: footholds per set, their
heights and the latency from a state to the set built from it.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import sys
from typing import Any

from controller_client.client import ClientConfig, FootholdClient
from foothold_api.errors import FootholdsError, TransportError
from foothold_api.messages import ErrorReply, ServiceStatus
from foothold_api.transport import ChannelEndpoints, CurveClientKeys, RequestTimeout

__all__ = ["register", "add_client_arguments", "run_client", "CONFIG_SECTIONS",
           "load_client_keys"]

#: Configuration sections of ``footholds config show``.
CONFIG_SECTIONS: dict[str, type] = {"client": ClientConfig}

log = logging.getLogger(__name__)


def add_client_arguments(p: argparse.ArgumentParser) -> None:
    """Options of the client command (shared by ``footholds client`` and ``python -m``)."""
    p.add_argument("--connect", default="tcp://127.0.0.1:5555",
                   help="service base endpoint (footholds PORT, state PORT+1, requests PORT+2; "
                        "default: %(default)s)")
    p.add_argument("--duration-s", type=float, default=5.0, help="walk duration (s)")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="how long to wait for the service to answer before walking (s)")
    p.add_argument("--config", help="YAML/TOML file; section 'client'")
    p.add_argument("--dump", metavar="PATH", help="write the received sets as JSON")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--curve-secret", metavar="FILE", help="client secret certificate")
    p.add_argument("--curve-server", metavar="FILE", help="server public certificate")


def _load_sections(path: str | None, mine: dict[str, type]) -> dict[str, Any]:
    from footholds.cli import load_command_sections

    return load_command_sections(path, mine)


def load_client_keys(secret_file: str | None, server_file: str | None) -> CurveClientKeys | None:
    """CurveZMQ client keys from the client's secret and the server's public certificate."""
    if secret_file is None and server_file is None:
        return None
    if secret_file is None or server_file is None:
        raise TransportError("CurveZMQ needs both --curve-secret and --curve-server")
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(secret_file)
        server_public, _ = zmq.auth.load_certificate(server_file)
    except (OSError, ValueError) as exc:
        raise TransportError(f"cannot load CurveZMQ certificates: {exc}") from exc
    if secret is None:
        raise TransportError(f"{secret_file}: not a secret certificate")
    return CurveClientKeys(public, secret, server_public)


def run_client(args: argparse.Namespace) -> int:
    """Walk, print the summary; exit status 1 when the service never answered or sent nothing."""
    cfg = _load_sections(args.config, CONFIG_SECTIONS)["client"]
    keys = load_client_keys(args.curve_secret, args.curve_server)
    with FootholdClient(ChannelEndpoints.from_base(args.connect), cfg, client_keys=keys) as cl:
        if not cl.wait_for_service(args.wait_s):
            print(f"footholds client: no answer from {args.connect} within {args.wait_s} s",
                  file=sys.stderr)
            return 1
        gc.freeze()  # start-up objects out of the collector's reach (see mapping_service.cli_map)
        cl.run(args.duration_s)
        summary = cl.summary()
        status: dict[str, Any] = {}
        try:
            reply = cl.request("status", timeout_s=1.0, retries=1)
        except RequestTimeout as exc:
            status = {"error": str(exc)}
        else:
            if isinstance(reply, ServiceStatus):
                status = {"state": reply.state, "counters": dict(reply.counters),
                          "stage_latency_ms": dict(reply.stage_latency_ms)}
            elif isinstance(reply, ErrorReply):
                status = {"error": f"{reply.code}: {reply.reason}"}
        if args.dump:
            cl.dump(args.dump)
    if args.json:
        print(json.dumps({"summary": summary.to_dict(), "service_status": status}))
    else:
        print(summary.format())
        if "counters" in status:
            c = status["counters"]
            print(f"  service: {status['state']}, {c.get('robot_states', 0)} states in, "
                  f"{c.get('sets_published', 0)} sets out, "
                  f"{c.get('state_rejected', 0) + c.get('request_rejected', 0)} rejected")
        elif status:
            print(f"  service status: {status['error']}")
    return 0 if summary.sets_received > 0 else 1


def register(sub: Any) -> None:
    """Add ``client`` to the ``footholds`` command."""
    p = sub.add_parser("client", help="demo controller client: walk and receive footholds")
    add_client_arguments(p)
    p.set_defaults(func=run_client)


def main(argv: list[str] | None = None) -> int:
    """``python -m controller_client``."""
    parser = argparse.ArgumentParser(prog="python -m controller_client",
                                     description="footholds demo controller client")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_client_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run_client(args)
    except FootholdsError as exc:
        print(f"controller_client: error: {exc}", file=sys.stderr)
        return 2
