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

The recording is read into memory before the first send (``--no-preload``
reads it frame by frame instead, for recordings too large for memory): the
sensor shares the cores with the service, and reading the built-in curb
recording frame by frame cost 2.4 ms of CPU per frame (7 % of a core at
30 Hz), re-spent on every ``--loop`` round. A frame is restamped by copying
the already validated message with a new header (0.01 ms) instead of
re-validating it through its constructor (0.4 ms per state and cloud).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from foothold_api.messages import PointCloudFrame, RobotState, restamp
from foothold_api.transport import ChannelEndpoints, StateSender

__all__ = ["register", "run_stream", "main"]

log = logging.getLogger(__name__)


#: One frame to send: (recorded stamp ns, state or None, cloud).
Frame = tuple[int, RobotState | None, PointCloudFrame]


def recording_frames(dataset: str) -> Iterator[Frame]:
    """(recorded stamp ns, state or None, cloud) of every frame of ``dataset``, in order."""
    from datasets.evaluate import resolve_dataset

    _, reader = resolve_dataset(dataset)
    for fr in reader:
        yield fr.cloud.header.stamp_ns, fr.state, fr.cloud


def stream_frames(rounds: Callable[[], Iterable[Frame]], send: Callable[[Any], bool], *,
                  rate: float, loop: bool, duration_s: float | None = None,
                  clock_ns: Callable[[], int] = time.monotonic_ns,
                  sleep: Callable[[float], None] = time.sleep) -> tuple[int, int]:
    """Send each frame's state and cloud at the recorded rate, restamped on ``clock_ns``.

    Parameters
    ----------
    rounds : callable () -> iterable of (recorded stamp ns, state or None, cloud)
        Called once per round (a preloaded list, or a fresh reader).
    send : callable (message) -> bool
        False when the message was dropped.
    rate : float
        1 = recorded rate, 2 = twice as fast, 0 = as fast as possible.
    loop : bool
        Start over at the end.
    duration_s : float, optional
        Stop after this long.
    clock_ns, sleep : callables
        The clock the messages are stamped on and the pacing sleep (seconds).

    Returns
    -------
    (int, int)
        Messages sent and dropped.
    """
    start = clock_ns()
    sent = dropped = 0
    n_round = 0
    while True:
        t0_rec: int | None = None
        t0 = 0
        for rec, state, cloud in rounds():
            if t0_rec is None:
                t0_rec, t0 = rec, clock_ns()
            if rate > 0:
                delay = (t0 + (rec - t0_rec) / rate - clock_ns()) * 1e-9
                if delay > 0:
                    sleep(delay)
            now = clock_ns()
            if duration_s is not None and (now - start) * 1e-9 > duration_s:
                return sent, dropped
            for m in ((cloud,) if state is None else (state, cloud)):
                if send(restamp(m, now)):
                    sent += 1
                else:
                    dropped += 1
        n_round += 1
        if not loop:
            return sent, dropped
        log.info("end of the recording (round %d): starting over", n_round)


def run_stream(args: argparse.Namespace) -> int:
    """Stream until the recording ends (or ``--duration-s``, or SIGTERM)."""
    endpoint = ChannelEndpoints.from_base(args.connect).state
    frames = list(recording_frames(args.dataset)) if args.preload else None
    if frames is not None:
        log.info("%s: %d frames read into memory", args.dataset, len(frames))

    def rounds() -> Iterable[Frame]:
        return frames if frames is not None else recording_frames(args.dataset)

    sender = StateSender(endpoint)
    try:
        sent, dropped = stream_frames(rounds, sender.send, rate=args.rate, loop=args.loop,
                                      duration_s=args.duration_s)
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
    p.add_argument("--no-preload", dest="preload", action="store_false",
                   help="read the recording frame by frame while streaming instead of into "
                        "memory first (for recordings too large for memory)")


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
