"""``footholds stream DATASET --connect BASE``: a sensor process that streams a recording live.

Reads a recording (any path :func:`datasets.open_dataset` opens, or
``builtin:NAME``) and sends, for every frame, the estimated ``RobotState``
and the ``PointCloudFrame`` to a mapping service's state socket (``BASE``
is the service's base endpoint: state on PORT+1), at the recorded rate
(``--rate 1``), faster or slower, restamped on this machine's monotonic
clock so that the service's ages and latencies are true end-to-end figures.
``--loop`` starts over at the end (the service sees a pose jump back to the
start and resets its map). ``python -m datasets.cli_stream`` runs the same.

Sends never block (``foothold_api.transport.StateSender``): with no service
listening, frames are dropped and counted, so the sensor can start first and
a service can restart under it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from typing import Any

from foothold_api.messages import Header
from foothold_api.transport import ChannelEndpoints, StateSender

__all__ = ["register", "run_stream", "main"]

log = logging.getLogger(__name__)


def run_stream(args: argparse.Namespace) -> int:
    """Stream until the recording ends (or ``--duration-s``, or SIGTERM)."""
    from datasets.evaluate import resolve_dataset

    endpoint = ChannelEndpoints.from_base(args.connect).state
    sender = StateSender(endpoint)
    start = time.monotonic()
    sent = dropped = 0
    try:
        rounds = 0
        while True:
            _, reader = resolve_dataset(args.dataset)
            t0_rec: int | None = None
            t0 = 0.0
            for fr in reader:
                rec = fr.cloud.header.stamp_ns
                if t0_rec is None:
                    t0_rec, t0 = rec, time.monotonic()
                if args.rate > 0:
                    delay = t0 + (rec - t0_rec) * 1e-9 / args.rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                if args.duration_s is not None and time.monotonic() - start > args.duration_s:
                    return _done(sent, dropped)
                now = time.monotonic_ns()
                msgs: list[Any] = []
                if fr.state is not None:
                    sh = fr.state.header
                    msgs.append(dataclasses.replace(fr.state,
                                                    header=Header(sh.seq, now, sh.frame_id)))
                ch = fr.cloud.header
                msgs.append(dataclasses.replace(fr.cloud, header=Header(ch.seq, now, ch.frame_id)))
                for m in msgs:
                    if sender.send(m):
                        sent += 1
                    else:
                        dropped += 1
            rounds += 1
            if not args.loop:
                break
            log.info("end of %s (round %d): starting over", args.dataset, rounds)
    finally:
        sender.close()
    return _done(sent, dropped)


def _done(sent: int, dropped: int) -> int:
    print(f"footholds stream: sent {sent} messages, dropped {dropped} (no service or full queue)",
          flush=True)
    return 0


def add_stream_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``footholds stream``."""
    p.add_argument("dataset", help="recording path or builtin:NAME")
    p.add_argument("--connect", default="tcp://127.0.0.1:5555",
                   help="the service's base endpoint (state on PORT+1) (default: %(default)s)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="1 = recorded rate, 2 = twice as fast, 0 = as fast as possible")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long")


def register(sub: Any) -> None:
    """Add ``stream`` to the ``footholds`` command."""
    p = sub.add_parser("stream", help="stream a recording to a mapping service (sensor process)")
    add_stream_arguments(p)
    p.set_defaults(func=run_stream)


def main(argv: list[str] | None = None) -> int:
    """``python -m datasets.cli_stream``."""
    from foothold_api.errors import FootholdsError

    parser = argparse.ArgumentParser(prog="python -m datasets.cli_stream",
                                     description="stream a recording to a mapping service")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_stream_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run_stream(args)
    except FootholdsError as exc:
        print(f"footholds stream: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
