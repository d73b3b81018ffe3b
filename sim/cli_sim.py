"""``footholds terrain``: inspect a built-in terrain; config sections of the simulator.

``footholds terrain stairs --set rise_m=0.15 --set tread_m=0.5`` prints a
summary (primitives, faces, bounds, heights along the course) and, with
``--json PATH``, writes the terrain's JSON description (the ground truth a
recording or the truth source can load with ``Terrain.from_json``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Any

import numpy as np

from foothold_api.errors import ConfigError
from sim.biped import BipedSpec
from sim.camera import CameraConfig
from sim.terrain import TERRAIN_NAMES, make_terrain
from sim.trajectory import WalkConfig
from sim.world import WorldConfig

__all__ = ["register", "CONFIG_SECTIONS", "parse_assignments"]

CONFIG_SECTIONS = {
    "sim_world": WorldConfig,
    "sim_camera": CameraConfig,
    "sim_walk": WalkConfig,
    "biped": BipedSpec,
}


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """``["rise_m=0.15", "direction=up"]`` -> ``{"rise_m": 0.15, "direction": "up"}``.

    Values are parsed as JSON when they can be (numbers, true/false, null,
    lists), otherwise kept as strings.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _cmd_terrain(args: argparse.Namespace) -> int:
    terrain = make_terrain(args.name, **parse_assignments(args.set or []))
    lo, hi = terrain.bounds_xy
    print(f"terrain {terrain.name}: {len(terrain.primitives)} primitives "
          f"({len(terrain.boxes())} boxes, {len(terrain.ramps())} ramps), "
          f"{len(terrain.faces())} faces, ground {terrain.ground_height_m}")
    print(f"bounds x [{lo[0]:.3f}, {hi[0]:.3f}] y [{lo[1]:.3f}, {hi[1]:.3f}] m")
    xs = np.arange(np.floor(lo[0]), hi[0] + 1e-9, args.step)
    hs = terrain.height(np.column_stack([xs, np.zeros_like(xs)]))
    print("height along y = 0:")
    for x, h in zip(xs, hs, strict=True):
        print(f"  x {x:7.3f}  z {'void' if np.isnan(h) else f'{h:.3f}'}")
    print("params: " + json.dumps(terrain.params, sort_keys=True))
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(terrain.to_json() + "\n")
        print(f"wrote {path}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("terrain", help="inspect a built-in terrain and write its JSON")
    p.add_argument("name", choices=TERRAIN_NAMES)
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="generator parameter (repeatable), e.g. rise_m=0.15")
    p.add_argument("--step", type=float, default=0.25, help="x spacing of the height listing")
    p.add_argument("--json", metavar="PATH", help="write the terrain JSON description")
    p.set_defaults(func=_cmd_terrain)
