"""``footholds map``: the mapping service process; ``footholds keygen``: CurveZMQ keys.

``footholds map --source truth:stairs [--bind tcp://127.0.0.1:5555]`` serves
the exact footholds of a built-in (or JSON) terrain around the robot position
it receives (the paper's ideal-terrain mode); ``--source pipeline`` runs the
perception pipeline on the ``PointCloudFrame`` s and ``RobotState`` s a sensor
process sends (``footholds stream``), ``--source replay:PATH`` plays a
recording into it, and ``--record-out FILE`` writes every published set
(JSON Lines, or a rosbag2/MCAP folder with ``--record-format mcap``:
:mod:`mapping_service.record_out`). ``python -m mapping_service``
runs the same command. A non-loopback ``--bind`` needs ``--curve-secret``
and ``--curve-allow`` (see ``foothold_api/PROTOCOL.md``, "Security").
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import pathlib
import signal
import sys
from typing import Any

from foothold_api.errors import ConfigError, TransportError
from foothold_api.transport import ChannelEndpoints, CurveServerKeys
from mapping_service.pipeline import PipelineConfig
from mapping_service.pipeline_source import (
    PipelineSource,
    PipelineSourceConfig,
    replay_into_service,
)
from mapping_service.record_out import open_set_writer
from mapping_service.service import MappingService, ServiceConfig
from mapping_service.truth_source import TruthSource, TruthSourceConfig, terrain_from_spec

__all__ = ["register", "add_map_arguments", "run_map", "CONFIG_SECTIONS", "load_server_keys",
           "check_realtime_priority", "set_realtime_priority"]

#: Configuration sections of ``footholds config show``.
CONFIG_SECTIONS: dict[str, type] = {"service": ServiceConfig, "truth_source": TruthSourceConfig,
                                    "pipeline_source": PipelineSourceConfig}

log = logging.getLogger(__name__)


def add_map_arguments(p: argparse.ArgumentParser) -> None:
    """Options of the service command (shared by ``footholds map`` and ``python -m``)."""
    p.add_argument("--source", default="truth:stairs",
                   help="foothold source: truth:NAME (flat, curb, stairs, stepping_stones, "
                        "slope, random) or truth:FILE.json; 'pipeline' (perception on the "
                        "PointCloudFrame and RobotState a sensor process sends to the state "
                        "socket); replay:PATH or replay:builtin:NAME (a recording played "
                        "into the pipeline) (default: %(default)s)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="replay speed: 1 = recorded rate, 0 = as fast as possible "
                        "(default: %(default)s)")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch CPU threads of the pipeline source (default %(default)s: on a "
                        "2-core machine a second OpenMP thread spinning between map updates "
                        "made the live pipeline 3x slower, measured)")
    p.add_argument("--warm-up-frames", type=int, default=3,
                   help="synthetic frames the pipeline source processes before the sockets "
                        "are bound, so a sensor's first frames do not pay the one-time costs "
                        "of a fresh process; 0 disables (default %(default)s)")
    p.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                   help="run the service loop (and its socket I/O thread) under the real-time "
                        "SCHED_FIFO policy at priority N (1-99; needs root or CAP_SYS_NICE), "
                        "set after the warm-up; 0 keeps the normal scheduler (default). On "
                        "a robot's shared CPU this keeps other processes from delaying a "
                        "frame (the kernel's real-time throttling still leaves them 5 %% of "
                        "each second)")
    p.add_argument("--record-out", metavar="FILE",
                   help="write every published FootholdSet to FILE (JSON Lines, one set a "
                        "line; or, with --record-format mcap, a new rosbag2/MCAP folder; see "
                        "mapping_service/record_out.py)")
    p.add_argument("--record-format", choices=("jsonl", "mcap"), default="jsonl",
                   help="format of --record-out (default: %(default)s)")
    p.add_argument("--terrain-param", action="append", default=[], metavar="KEY=VALUE",
                   help="built-in terrain parameter, e.g. rise_m=0.1 (repeatable)")
    p.add_argument("--bind", default="tcp://127.0.0.1:5555",
                   help="base endpoint: footholds on PORT, state on PORT+1, requests on PORT+2; "
                        "PORT 0 picks free ports (default: %(default)s)")
    p.add_argument("--duration-s", type=float, default=None,
                   help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--config", help="YAML/TOML file; sections 'service', 'truth_source', "
                                    "'pipeline_source' and 'pipeline'")
    p.add_argument("--curve-secret", metavar="FILE",
                   help="server secret certificate (footholds keygen); enables CurveZMQ")
    p.add_argument("--curve-allow", metavar="DIR",
                   help="directory of the public certificates of the clients to admit")


def _parse_params(items: list[str]) -> dict[str, Any]:
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--terrain-param {item!r}: expected KEY=VALUE")
        out[key] = yaml.safe_load(value)
    return out


def _load_sections(path: str | None, mine: dict[str, type]) -> dict[str, Any]:
    from footholds.cli import load_command_sections

    return load_command_sections(path, mine)


def load_server_keys(secret_file: str | None, allow_dir: str | None) -> CurveServerKeys | None:
    """CurveZMQ server keys from a secret certificate and a directory of client certificates."""
    if secret_file is None and allow_dir is None:
        return None
    if secret_file is None or allow_dir is None:
        raise TransportError("CurveZMQ needs both --curve-secret and --curve-allow")
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(secret_file)
        if secret is None:
            raise TransportError(f"{secret_file}: not a secret certificate")
        d = pathlib.Path(allow_dir)
        if not d.is_dir():
            raise TransportError(f"--curve-allow {allow_dir}: not a directory")
        allowed = frozenset(zmq.auth.load_certificates(str(d)))
    except (OSError, ValueError) as exc:
        raise TransportError(f"cannot load CurveZMQ certificates: {exc}") from exc
    return CurveServerKeys(public, secret, allowed)


def check_realtime_priority(priority: int) -> None:
    """Raise :class:`ConfigError` unless ``priority`` is 0 or a SCHED_FIFO priority here."""
    if isinstance(priority, bool) or not isinstance(priority, int) or priority < 0:
        raise ConfigError(f"--realtime-priority must be an int >= 0, got {priority!r}")
    if priority == 0:
        return
    if not hasattr(os, "sched_setscheduler"):
        raise ConfigError("--realtime-priority: SCHED_FIFO is not available on this platform")
    top = os.sched_get_priority_max(os.SCHED_FIFO)
    if priority > top:
        raise ConfigError(f"--realtime-priority must be at most {top}, got {priority}")


def set_realtime_priority(priority: int) -> None:
    """Put the calling thread under SCHED_FIFO at ``priority`` (0: leave the scheduler alone).

    Threads it starts afterwards (ZeroMQ's I/O thread of a new context)
    inherit the policy.

    Raises
    ------
    ConfigError
        An invalid ``priority`` (:func:`check_realtime_priority`), or no
        permission to use SCHED_FIFO.
    """
    check_realtime_priority(priority)
    if priority == 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        raise ConfigError(f"--realtime-priority {priority}: not permitted ({exc}); run as "
                          f"root or grant CAP_SYS_NICE") from exc
    log.info("service loop under SCHED_FIFO priority %d", priority)


def run_map(args: argparse.Namespace) -> int:
    """Run the service until ``--duration-s`` passes or SIGINT/SIGTERM."""
    cfgs = _load_sections(args.config, {**CONFIG_SECTIONS, "pipeline": PipelineConfig})
    service_cfg, truth_cfg = cfgs["service"], cfgs["truth_source"]
    keys = load_server_keys(args.curve_secret, args.curve_allow)
    check_realtime_priority(args.realtime_priority)  # before the slow warm-up
    source: TruthSource | PipelineSource
    replay: str | None = None
    if args.source == "pipeline" or args.source.startswith("replay:"):
        import torch

        torch.set_num_threads(max(1, args.torch_threads))
        source = PipelineSource(cfgs["pipeline_source"], cfgs["pipeline"])
        if args.warm_up_frames > 0:
            # Before the sockets are bound: a sensor's first frames never pay the one-time
            # costs of a fresh process (PipelineSource.warm_up).
            worst = source.warm_up(args.warm_up_frames)
            log.info("pipeline warmed up on %d synthetic frames (slowest %.0f ms)",
                     args.warm_up_frames, 1e3 * worst)
        replay = args.source.split(":", 1)[1] if args.source.startswith("replay:") else None
        label = args.source
    else:
        terrain = terrain_from_spec(args.source, _parse_params(args.terrain_param))
        source = TruthSource(terrain, truth_cfg)
        label = f"{args.source} ({terrain.name})"
    writer = open_set_writer(args.record_out, args.record_format) if args.record_out else None
    # Everything allocated so far (modules, torch, the warmed-up pipeline) lives as long as the
    # process: move it out of the collector's reach. A full collection over it took 0.3 s on
    # this 2-core machine (215 k tracked objects with torch imported), 0 ms after the freeze.
    gc.freeze()
    # After the warm-up (which would otherwise hold a core at real-time priority) and before
    # the sockets' context starts its I/O thread, which inherits the policy.
    set_realtime_priority(args.realtime_priority)
    stop = {"flag": False}

    def _stop(signum: int, frame: object) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        # The pipeline's footholds change only with a point cloud: no set per state.
        with MappingService(source, ChannelEndpoints.from_base(args.bind), service_cfg,
                            server_keys=keys, on_publish=writer,
                            publish_on_state=not isinstance(source, PipelineSource)) as svc:
            e = svc.endpoints
            print(f"footholds map: serving {label} "
                  f"footholds={e.footholds} state={e.state} request={e.request}", flush=True)
            if replay is not None and isinstance(source, PipelineSource):
                from datasets.evaluate import resolve_dataset

                _, reader = resolve_dataset(replay)
                n = replay_into_service(svc, source, ((fr.cloud, fr.state) for fr in reader),
                                        rate=args.rate, should_stop=lambda: stop["flag"])
                print(f"footholds map: replayed {n} frames of {replay}", flush=True)
            else:
                svc.run(args.duration_s, should_stop=lambda: stop["flag"])
            c = svc.status().counters
            print(f"footholds map: stopped; states {c['robot_states']}, sets published "
                  f"{c['sets_published']}, rejected state {c['state_rejected']} / request "
                  f"{c['request_rejected']}", flush=True)
            if isinstance(source, PipelineSource):
                sc = source.counters
                print(f"footholds map: point clouds received {sc['frames_received']}, processed "
                      f"{sc['frames_processed']}, dropped {sc['frames_dropped']}, failed "
                      f"{sc['frames_failed']}, map resets {sc['pose_resets'] + sc['time_resets']}",
                      flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if writer is not None:
            writer.close()
            print(f"footholds map: {writer.n_written} sets written to {args.record_out}",
                  flush=True)
    return 0


def _run_keygen(args: argparse.Namespace) -> int:
    import zmq.auth

    d = pathlib.Path(args.directory)
    d.mkdir(parents=True, exist_ok=True)
    for name in args.name:
        pub, sec = zmq.auth.create_certificates(str(d), name)
        print(f"wrote {pub} and {sec}")
    return 0


def register(sub: Any) -> None:
    """Add ``map`` and ``keygen`` to the ``footholds`` command."""
    p = sub.add_parser("map", help="run the mapping service (ideal-terrain source: truth:NAME)")
    add_map_arguments(p)
    p.set_defaults(func=run_map)
    k = sub.add_parser("keygen", help="create CurveZMQ certificates (NAME.key, NAME.key_secret)")
    k.add_argument("directory")
    k.add_argument("--name", action="append", default=None,
                   help="certificate name (repeatable; default: server and client)")
    k.set_defaults(func=lambda a: _run_keygen(
        argparse.Namespace(directory=a.directory, name=a.name or ["server", "client"])))


def main(argv: list[str] | None = None) -> int:
    """``python -m mapping_service``."""
    from foothold_api.errors import FootholdsError

    parser = argparse.ArgumentParser(prog="python -m mapping_service",
                                     description="footholds mapping service")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_map_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run_map(args)
    except FootholdsError as exc:
        print(f"mapping_service: error: {exc}", file=sys.stderr)
        return 2
