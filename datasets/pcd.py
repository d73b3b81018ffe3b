"""PCD / PLY point-cloud files and the pose file that goes with a folder of them.

Point clouds are read with open3d (PCD ASCII / binary / binary_compressed,
PLY). The PCD header is checked first, so a truncated or malformed file is
reported with its name and what is wrong instead of coming back empty.

Pose file
---------
A text file, one line per point-cloud file (in the folder's natural name
order; ``#`` starts a comment line, blank lines are ignored)::

    # stamp_s  x  y  z  qw  qx  qy  qz
    0.000000000  0.0  0.0  1.2  0.924  0.0  0.383  0.0
    0.100000000  0.05 0.0  1.2  0.924  0.0  0.383  0.0

- ``stamp_s``: capture time in seconds, a decimal number (read exactly to
  integer nanoseconds, so epoch stamps keep their nanoseconds);
- ``x y z``: position of the sensor in odom, metres;
- ``qw qx qy qz``: orientation of the sensor in odom, a quaternion in
  (w, x, y, z) order (normalised on reading).

Together they are ``T_odom_sensor``: a point ``p`` of the file maps to
``R p + t`` in odom. Fields may be separated by spaces, tabs or commas.

Examples
--------
>>> import tempfile, pathlib, numpy as np
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_pcd(d / "a.pcd", np.array([[1, 2, 3], [4, 5, 6]], np.float32))
>>> read_points(d / "a.pcd")[0].tolist()
[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
>>> _ = (d / "poses.txt").write_text("1.5 0 0 1 1 0 0 0\\n")
>>> stamp, T = read_pose_file(d / "poses.txt")[0]
>>> stamp, float(T[2, 3])
(1500000000, 1.0)
"""

from __future__ import annotations

import pathlib
import re
from collections.abc import Sequence

import numpy as np

from datasets.errors import DatasetError
from datasets.transforms import matrix_to_pose, pose_matrix

__all__ = ["read_points", "write_pcd", "read_pose_file", "write_pose_file", "parse_stamp"]

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")


def _pcd_header(path: pathlib.Path) -> tuple[dict[str, list[str]], int]:
    """Header fields of a PCD file and the byte offset where its data starts."""
    with path.open("rb") as f:
        head = f.read(4096)
    fields: dict[str, list[str]] = {}
    pos = 0
    line_no = 0
    while True:
        end = head.find(b"\n", pos)
        if end < 0:
            raise DatasetError(f"{path}: PCD header ends before its DATA line "
                               f"(line {line_no + 1})")
        line_no += 1
        line = head[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        if key not in _PCD_KEYS:
            raise DatasetError(f"{path}: line {line_no}: unknown PCD header key {key!r}")
        fields[key] = vals
        if key == "DATA":
            break
    for k in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "POINTS", "DATA"):
        if k not in fields:
            raise DatasetError(f"{path}: PCD header lacks {k}")
    if not {"x", "y", "z"} <= set(fields["FIELDS"]):
        raise DatasetError(f"{path}: PCD has no x, y, z fields (FIELDS {fields['FIELDS']})")
    return fields, pos


def _check_pcd(path: pathlib.Path) -> tuple[int, tuple[int, int] | None]:
    fields, data_start = _pcd_header(path)
    try:
        width, height, npts = (int(fields["WIDTH"][0]), int(fields["HEIGHT"][0]),
                               int(fields["POINTS"][0]))
        sizes = [int(s) for s in fields["SIZE"]]
        counts = [int(c) for c in fields.get("COUNT", ["1"] * len(sizes))]
    except (ValueError, IndexError) as exc:
        raise DatasetError(f"{path}: malformed PCD header: {exc}") from None
    if width * height != npts:
        raise DatasetError(f"{path}: PCD header WIDTH*HEIGHT {width}x{height} != POINTS {npts}")
    mode = fields["DATA"][0] if fields["DATA"] else ""
    if mode == "binary":
        need = data_start + npts * sum(s * c for s, c in zip(sizes, counts, strict=False))
        have = path.stat().st_size
        if have < need:
            raise DatasetError(f"{path}: binary PCD truncated: {have} bytes, the header's "
                               f"{npts} points need {need} (data starts at byte {data_start})")
    elif mode not in ("ascii", "binary_compressed"):
        raise DatasetError(f"{path}: unknown PCD DATA mode {mode!r}")
    return npts, ((height, width) if height > 1 else None)


def read_points(path: str | pathlib.Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Points (N, 3) float32 of a PCD or PLY file and the image shape of an organised PCD.

    Invalid points (NaN) are kept, so organised clouds keep their pixel order;
    infinite values become NaN.

    Raises
    ------
    DatasetError
        Missing, truncated or unreadable file (the message names it).
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: no such file")
    suffix = p.suffix.lower()
    expected, shape = (None, None)
    if suffix == ".pcd":
        expected, shape = _check_pcd(p)
    elif suffix != ".ply":
        raise DatasetError(f"{p}: expected a .pcd or .ply file")
    import open3d as o3d

    pc = o3d.io.read_point_cloud(p, remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(pc.points, dtype=np.float64)
    if expected is not None and pts.shape[0] != expected:
        raise DatasetError(f"{p}: open3d read {pts.shape[0]} of the {expected} points the header "
                           f"announces; the file is damaged")
    if expected is None and pts.shape[0] == 0 and p.stat().st_size > 0:
        head = p.read_bytes()[:4]
        if head != b"ply\n" and head[:3] != b"ply":
            raise DatasetError(f"{p}: not a PLY file (starts with {head!r})")
        raise DatasetError(f"{p}: PLY file holds no readable vertices (damaged or empty)")
    out = pts.astype(np.float32)
    out[~np.isfinite(out)] = np.nan
    return out, shape


def write_pcd(path: str | pathlib.Path, points: np.ndarray,
              image_shape: tuple[int, int] | None = None) -> None:
    """Write points (N, 3) as a binary PCD v0.7 with float32 x, y, z.

    ``image_shape`` (rows, cols) writes an organised cloud (HEIGHT rows).
    """
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DatasetError(f"write_pcd: points must be (N, 3), got {pts.shape}")
    rows, cols = image_shape if image_shape is not None else (1, pts.shape[0])
    if rows * cols != pts.shape[0]:
        raise DatasetError(f"write_pcd: image_shape {image_shape} does not match {pts.shape[0]}")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
        f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {cols}\nHEIGHT {rows}\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {pts.shape[0]}\nDATA binary\n"
    )
    pathlib.Path(path).write_bytes(header.encode("ascii") + pts.tobytes())


_STAMP = re.compile(r"^(\d+)(?:\.(\d{1,9}))?$")


def parse_stamp(text: str) -> int:
    """Integer nanoseconds of a decimal seconds string (``"12.5"`` -> 12500000000)."""
    m = _STAMP.match(text)
    if not m:
        raise DatasetError(f"stamp {text!r} is not a non-negative decimal number of seconds "
                           f"with at most 9 decimals")
    frac = (m.group(2) or "").ljust(9, "0")
    return int(m.group(1)) * 10**9 + int(frac)


def read_pose_file(path: str | pathlib.Path) -> list[tuple[int, np.ndarray]]:
    """``(stamp_ns, T_odom_sensor)`` per line of a pose file (format in the module notes).

    Raises
    ------
    DatasetError
        Naming the file and line of the first malformed entry.
    """
    p = pathlib.Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{p}: cannot read pose file: {exc}") from None
    out: list[tuple[int, np.ndarray]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = [c for c in re.split(r"[\s,]+", line) if c]
        if len(cols) != 8:
            raise DatasetError(f"{p}: line {n}: expected 8 fields (stamp_s x y z qw qx qy qz), "
                               f"got {len(cols)}")
        try:
            stamp = parse_stamp(cols[0])
            vals = [float(c) for c in cols[1:]]
            T = pose_matrix(vals[:3], vals[3:])
        except (ValueError, DatasetError) as exc:
            raise DatasetError(f"{p}: line {n}: {exc}") from None
        if out and stamp < out[-1][0]:
            raise DatasetError(f"{p}: line {n}: stamp goes back in time")
        out.append((stamp, T))
    return out


def write_pose_file(path: str | pathlib.Path, poses: Sequence[tuple[int, np.ndarray]]) -> None:
    """Write ``(stamp_ns, T_odom_sensor)`` entries in the pose-file format (17 digits)."""
    lines = ["# stamp_s x y z qw qx qy qz"]
    for stamp, T in poses:
        pos, q = matrix_to_pose(T)
        s = f"{stamp // 10**9}.{stamp % 10**9:09d}"
        lines.append(" ".join([s] + [f"{v:.17g}" for v in (*pos, *q)]))
    pathlib.Path(path).write_text("\n".join(lines) + "\n")
