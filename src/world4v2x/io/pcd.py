"""PCD v0.7 point clouds as written by Open3D (and older PCL-style writers).

The OPV2V/V2XSet dumper stores LiDAR intensity in the red byte of a packed colour: bits =
r<<16 | g<<8 | b with r = round(intensity * 255). Open3D >= 0.17 declares that column ``U``
(uint32); older writers declare ``F`` and store the same 32 bits as a float32. A plain
``intensity`` field is accepted too. ``DATA ascii`` and ``DATA binary`` are read;
``binary_compressed`` is refused with a clear error.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

_NP_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("U", 1): np.uint8, ("U", 2): np.uint16,
             ("U", 4): np.uint32, ("U", 8): np.uint64, ("I", 1): np.int8, ("I", 2): np.int16,
             ("I", 4): np.int32, ("I", 8): np.int64}


class PCDError(ValueError):
    """A .pcd file cannot be read; the message names the file and the problem."""


def _parse_header(raw: bytes, path) -> tuple[dict, int]:
    header: dict = {}
    pos = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise PCDError(f"{path}: truncated header (no DATA line)")
        line = raw[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, _, rest = line.partition(" ")
        header[key.upper()] = rest.split()
        if key.upper() == "DATA":
            return header, pos


def _layout(header: dict, path):
    for k in ("FIELDS", "SIZE", "TYPE"):
        if k not in header:
            raise PCDError(f"{path}: header lacks the {k} line")
    fields = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise PCDError(f"{path}: FIELDS, SIZE, TYPE and COUNT have different lengths")
    for f, t, s in zip(fields, types, sizes):
        if (t, s) not in _NP_TYPES:
            raise PCDError(f"{path}: field '{f}': unsupported TYPE/SIZE {t}{s} (expected F4/F8, U1-U8, I1-I8)")
    wh = None
    if "WIDTH" in header:
        wh = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    n = int(header["POINTS"][0]) if "POINTS" in header else (wh or 0)
    if wh is not None and wh != n:
        raise PCDError(f"{path}: header disagrees with itself: WIDTH x HEIGHT = {wh} but POINTS = {n}")
    if n < 0:
        raise PCDError(f"{path}: negative point count {n} in the header")
    for f in ("x", "y", "z"):
        if f not in fields:
            raise PCDError(f"{path}: no '{f}' field (fields: {fields})")
    return fields, sizes, types, counts, n


def _intensity(cols: dict, types: dict, path) -> np.ndarray:
    if "intensity" in cols:
        return cols["intensity"].astype(np.float32)
    for name in ("rgb", "rgba"):
        if name in cols:
            v = cols[name]
            if types[name] == "F":
                bits = np.asarray(v, dtype=np.float32).view(np.uint32)
            else:
                bits = np.asarray(v).astype(np.uint32)
            return (((bits >> 16) & 255).astype(np.float32) / 255.0).astype(np.float32)
    raise PCDError(f"{path}: no intensity source (expected an 'rgb' or 'intensity' field)")


def read_pcd(path) -> np.ndarray:
    """Reads a .pcd file -> (N, 4) float32 ``x, y, z, intensity`` in the sensor's frame."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise PCDError(f"{path}: cannot read: {exc}") from exc
    try:
        header, start = _parse_header(raw, path)
        fields, sizes, types, counts, n = _layout(header, path)
    except (ValueError, IndexError) as exc:
        if isinstance(exc, PCDError):
            raise
        raise PCDError(f"{path}: malformed header: {exc}") from exc
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    ftypes = dict(zip(fields, types))
    width = sum(counts)
    if kind == "ascii":
        body = raw[start:]
        try:
            # np.fromstring's text mode is a C loop over whitespace-separated numbers: several
            # times faster than loadtxt on a 100k-point cloud.
            with warnings.catch_warnings():
                # a non-numeric token ends the parse early (with a DeprecationWarning); the count
                # check below turns that into a clear error
                warnings.simplefilter("ignore", DeprecationWarning)
                vals = np.fromstring(body, dtype=np.float64, sep=" ") if body.strip() else np.zeros(0)
        except ValueError as exc:
            raise PCDError(f"{path}: unparsable ASCII body (non-numeric data): {exc}") from exc
        if vals.size != n * width:
            raise PCDError(
                f"{path}: ASCII body holds {vals.size} numbers, header promises {n} points x {width} "
                "values (truncated or non-numeric data)"
            )
        table = vals.reshape(n, width)
        cols, col = {}, 0
        for f, t, c in zip(fields, types, counts):
            v = table[:, col]
            if t == "F" and f in ("rgb", "rgba"):
                v = v.astype(np.float32)
            cols[f] = v
            col += c
    elif kind == "binary":
        try:
            dt = np.dtype([(f, _NP_TYPES[(t, s)]) if c == 1 else (f, _NP_TYPES[(t, s)], (c,))
                           for f, s, t, c in zip(fields, sizes, types, counts)])
        except KeyError as exc:
            raise PCDError(f"{path}: unsupported TYPE/SIZE {exc}") from exc
        need = n * dt.itemsize
        have = len(raw) - start
        # one trailing newline is tolerated; anything else means header and body disagree
        if have < need or (have > need and not (have == need + 1 and raw.endswith(b"\n"))):
            what = "truncated" if have < need else "trailing data: the header describes fewer points"
            raise PCDError(f"{path}: binary body is {have} bytes, {need} expected ({what})")
        arr = np.frombuffer(raw, dtype=dt, count=n, offset=start)
        cols = {f: arr[f] for f in fields}
    elif kind == "binary_compressed":
        raise PCDError(f"{path}: DATA binary_compressed is not supported; re-save as ascii or binary")
    else:
        raise PCDError(f"{path}: unknown DATA kind {header['DATA']}")
    out = np.empty((n, 4), dtype=np.float32)
    out[:, 0], out[:, 1], out[:, 2] = cols["x"], cols["y"], cols["z"]
    out[:, 3] = _intensity(cols, ftypes, path)
    if not np.isfinite(out[:, :3]).all():
        bad = int((~np.isfinite(out[:, :3])).any(axis=1).sum())
        raise PCDError(f"{path}: {bad} points with NaN or infinite coordinates")
    if not np.isfinite(out[:, 3]).all():
        raise PCDError(f"{path}: {int((~np.isfinite(out[:, 3])).sum())} points with NaN or infinite intensity")
    return out


def write_pcd(path, points: np.ndarray, binary: bool = False) -> None:
    """Writes (N, 4) x, y, z, intensity in Open3D's layout (``FIELDS x y z rgb``, ``TYPE F F F U``).

    Intensity goes to the red byte (r = round(i * 255)), as the OPV2V dumper does. The file is
    written to a temporary name and renamed, so a crash never leaves a partial cloud.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"write_pcd: points must be (N, 4), got {pts.shape}")
    n = len(pts)
    r = np.clip(np.rint(pts[:, 3].astype(np.float64) * 255.0), 0, 255).astype(np.uint32)
    rgb = r << 16
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\n"
        f"TYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        _write_body(tmp, header, pts, rgb, n, binary)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing half-written is left, the old file stays
        raise


def _write_body(tmp: Path, header: str, pts: np.ndarray, rgb: np.ndarray, n: int, binary: bool) -> None:
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        if binary:
            rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
            rec["x"], rec["y"], rec["z"], rec["rgb"] = pts[:, 0], pts[:, 1], pts[:, 2], rgb
            fh.write(rec.tobytes())
        elif n:
            # Open3D writes 10 significant digits per coordinate and the colour as an integer
            fmt = "%.10g %.10g %.10g %d\n" * n
            flat = np.empty((n, 4), dtype=object)
            flat[:, :3] = pts[:, :3].astype(np.float64)
            flat[:, 3] = rgb.astype(np.int64)
            fh.write((fmt % tuple(flat.ravel())).encode("ascii"))
