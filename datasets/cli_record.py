"""``footholds record`` and ``footholds dataset``: make and inspect recordings.

- ``footholds record --terrain stairs --seconds 20 --out PATH`` simulates a
  scripted walk with the depth camera and writes a rosbag2 (MCAP) at PATH.
- ``footholds dataset info PATH`` lists what a recording or file folder holds.
- ``footholds dataset builtin NAME`` prints the path of a built-in recording,
  generating it on first use.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shutil
import sys
from typing import Any

from datasets.errors import DatasetError
from datasets.readers import BagReaderConfig
from datasets.sim_recording import RecordingConfig

__all__ = ["register", "CONFIG_SECTIONS"]

CONFIG_SECTIONS = {"recording": RecordingConfig, "dataset_reader": BagReaderConfig}


class _Bar:
    """tqdm progress bar fed by ``progress(done, total)`` callbacks."""

    def __init__(self, enabled: bool, desc: str) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=0, unit="step", desc=desc, disable=not enabled, file=sys.stderr)

    def __call__(self, done: int, total: int) -> None:
        if self.bar.total != total:
            self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def _recording_config(args: argparse.Namespace) -> RecordingConfig:
    from foothold_api.config import from_mapping, load_file

    data: dict[str, Any] = {}
    if args.config:
        # Other sections of a shared file belong to other commands; "recording" is ours.
        sections = load_file(args.config)
        data.update(sections.get("recording") or {})
    flags = {"terrain": args.terrain, "terrain_seed": args.terrain_seed,
             "seconds": args.seconds, "seed": args.seed, "speed_mps": args.speed,
             "camera_period_s": args.camera_period, "width_px": args.width,
             "height_px": args.height}
    data.update({k: v for k, v in flags.items() if v is not None})
    if args.no_noise:
        data["noise"] = False
    if args.set:
        from sim.cli_sim import parse_assignments

        data["terrain_params"] = {**data.get("terrain_params", {}), **parse_assignments(args.set)}
    return from_mapping(RecordingConfig, data)


def _is_bag_dir(p: pathlib.Path) -> bool:
    names = {q.name for q in p.iterdir()}
    return all(n == "metadata.yaml" or n.endswith(".mcap") for n in names)


def _cmd_record(args: argparse.Namespace) -> int:
    from datasets.sim_recording import record_simulation

    cfg = _recording_config(args)
    out = pathlib.Path(args.out)
    if out.exists():
        if not args.overwrite:
            raise DatasetError(f"{out}: exists already (use --overwrite to replace a recording)")
        if not out.is_dir() or not _is_bag_dir(out):
            raise DatasetError(f"{out}: --overwrite only replaces a rosbag2 recording folder "
                               f"(metadata.yaml and .mcap files)")
        shutil.rmtree(out)
    bar = _Bar(not args.quiet, f"record {cfg.terrain}")
    try:
        rec = record_simulation(out, cfg, progress=bar)
    finally:
        bar.close()
    print(f"wrote {out}: {rec.frames_written} camera frames, {rec.states_written} states "
          f"({cfg.terrain}, {cfg.seconds:g} s, seed {cfg.seed})")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from datasets.readers import RosbagReader, open_dataset
    from foothold_api.config import from_mapping, load_file

    path = pathlib.Path(args.path)
    if path.suffix in (".bag", ".db3", ".mcap") or path.is_dir() and (
            any(path.glob("*.mcap")) or any(path.glob("*.db3"))):
        data: dict[str, Any] = {}
        if args.config:
            data.update(load_file(args.config).get("dataset_reader") or {})
        if args.cloud_topic:
            data.setdefault("topics", {})
            data["topics"] = {**data["topics"], "cloud": args.cloud_topic}
        reader: Any = RosbagReader(path, from_mapping(BagReaderConfig, data))
    else:
        reader = open_dataset(path)
    n = 0
    first: int | None = None
    last: int | None = None
    points = 0
    with_state = with_truth = 0
    for f in reader:
        n += 1
        first = f.stamp_ns if first is None else first
        last = f.stamp_ns
        points += int(np.isfinite(f.cloud.points).all(axis=1).sum())
        with_state += f.state is not None
        with_truth += f.truth is not None
    print(f"{args.path}: {type(reader).__name__}")
    if isinstance(reader, RosbagReader):
        for topic, ty in sorted(reader.source.topics.items()):
            print(f"  topic {topic}: {ty}")
        print(f"  cloud topic: {reader.cloud_topic}")
        if reader.info:
            print(f"  recording: {reader.info.get('recording')}")
        if reader.skipped:
            print(f"  clouds skipped for want of a pose: {reader.skipped}")
        if reader.source.truncation is not None:
            t = reader.source.truncation
            print(f"  UNFINISHED: truncated at byte {t.offset}: {t.reason}")
    span = (last - first) * 1e-9 if first is not None and last is not None else 0.0
    print(f"  frames: {n} over {span:.3f} s, {points} valid points, "
          f"{with_state} with state estimate, {with_truth} with ground truth")
    return 0


def _cmd_builtin(args: argparse.Namespace) -> int:
    from datasets.builtin import BUILTIN, builtin_recording

    if args.list:
        for name, cfg in BUILTIN.items():
            print(f"{name}: {dataclasses.asdict(cfg)}")
        return 0
    if not args.name:
        raise DatasetError(f"give a built-in recording name: {sorted(BUILTIN)}")
    bar = _Bar(not args.quiet, f"generate {args.name}")
    try:
        path = builtin_recording(args.name, seed=args.seed, progress=bar)
    finally:
        bar.close()
    print(path)
    return 0


def register(sub: Any) -> None:
    """Add ``record`` and ``dataset`` to the ``footholds`` command."""
    p = sub.add_parser("record", help="simulate a scripted walk and record a rosbag2 (MCAP)")
    p.add_argument("--out", required=True, help="rosbag2 folder to create")
    p.add_argument("--terrain", help="flat, curb, stairs, stepping_stones, slope, random")
    p.add_argument("--terrain-seed", type=int, help="seed of stepping_stones / random terrains")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="terrain generator parameter (repeatable), e.g. tread_m=0.5 "
                        "direction=up_down (see `footholds terrain`)")
    p.add_argument("--seconds", type=float, help="duration, simulated seconds (default 20)")
    p.add_argument("--seed", type=int, help="seed of the estimate drift and camera noise")
    p.add_argument("--speed", type=float, help="walking speed, m/s")
    p.add_argument("--camera-period", type=float, help="seconds between frames (default 0.03)")
    p.add_argument("--width", type=int, help="camera width, pixels (default 160)")
    p.add_argument("--height", type=int, help="camera height, pixels (default 90)")
    p.add_argument("--no-noise", action="store_true", help="switch the camera noise off")
    p.add_argument("--config", help="YAML/TOML file; its 'recording' section sets defaults")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_record)

    d = sub.add_parser("dataset", help="inspect recordings; built-in recordings")
    dsub = d.add_subparsers(dest="dataset_command", metavar="ACTION")
    i = dsub.add_parser("info", help="what a rosbag, PCD folder or elevation image holds")
    i.add_argument("path")
    i.add_argument("--cloud-topic", help="PointCloud2 topic of a rosbag")
    i.add_argument("--config", help="YAML/TOML; its 'dataset_reader' section configures rosbags")
    i.set_defaults(func=_cmd_info)
    b = dsub.add_parser("builtin", help="path of a built-in recording (generated on first use)")
    b.add_argument("name", nargs="?")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--list", action="store_true", help="list the built-in recordings")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_builtin)
    d.set_defaults(func=lambda a: (d.print_help(), 2)[1])
