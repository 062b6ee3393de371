"""PCL's own programs as peers: the points go in and come out as binary PCD files.

``pcl_mls_smoothing`` (Debian ``pcl-tools``) is run as a whole process, as a user would;
:func:`available` says whether it is installed (a benchmark row is skipped, with a reason,
where it is not).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["available", "write_pcd", "read_pcd", "pcl_mls", "pcl_factor", "median_spacing", "lidar_cloud", "LAS"]

LAS = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "autzen_trim.laz"
TUNE = Path(__file__).resolve().parent / "results" / "smooth_tune.json"
PCL_FACTOR_FALLBACK = 5.0  # the issue's own setting, where smooth_tune.py has not run


def median_spacing(xyz: np.ndarray, workers: int = 1) -> float:
    """The median nearest-neighbour distance of (N, 3) points: what PCL MLS's radius is a multiple of."""
    from scipy.spatial import cKDTree

    return float(np.median(cKDTree(xyz).query(xyz, k=2, workers=workers)[0][:, 1]))


def lidar_cloud(points: int) -> np.ndarray:
    """(points, 3) offset copies of ``autzen_trim.laz`` side by side in x (the last copy cut
    short), moved to start at the origin so that float32 files keep millimetres."""
    from pcstream.io import read

    xyz = read(LAS)[0].xyz
    width = np.ptp(xyz[:, 0]) * 1.05
    copies = -(-points // len(xyz))
    cloud = np.concatenate([xyz + [i * width, 0.0, 0.0] for i in range(copies)])[:points]
    return cloud - cloud.min(axis=0)


def pcl_factor() -> float:
    """PCL MLS's radius in median spacings, as ``smooth_tune.py`` chose it on training shapes."""
    if TUNE.exists():
        factor = json.loads(TUNE.read_text())["meta"].get("pcl_factor")
        if factor:
            return float(factor)
    return PCL_FACTOR_FALLBACK


def available(program: str = "pcl_mls_smoothing") -> bool:
    return shutil.which(program) is not None


def write_pcd(path: Path, xyz: np.ndarray) -> None:
    """(N, 3) points as a binary float32 PCD (PCL's programs read float32 x y z)."""
    n = len(xyz)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
              f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    path.write_bytes(header.encode("ascii") + np.ascontiguousarray(xyz, np.float32).tobytes())


def read_pcd(path: Path) -> np.ndarray:
    """(N, 3) float64 x y z of a PCD written by PCL (binary or ascii; other fields skipped)."""
    raw = path.read_bytes()
    end = raw.index(b"DATA ")
    stop = raw.index(b"\n", end)
    header = dict(line.split(" ", 1) for line in raw[:end].decode("ascii").splitlines() if line and line[0] != "#")
    fields, sizes = header["FIELDS"].split(), [int(s) for s in header["SIZE"].split()]
    n, kind = int(header["POINTS"]), raw[end + 5:stop].decode("ascii").strip()
    if kind == "ascii":
        table = np.loadtxt(raw[stop + 1:].decode("ascii").splitlines(), ndmin=2)
        return table[:, [fields.index(c) for c in "xyz"]].astype(np.float64)
    if kind != "binary":
        raise ValueError(f"{path}: PCD DATA {kind} not read here")
    counts = [int(c) for c in header.get("COUNT", " ".join("1" * len(fields))).split()]
    dtype = np.dtype([(f"{f}{i}" if f == "_" else f, (f"<f{s}" if t == "F" else f"<u{s}", (c,)) if c > 1 else
                       (f"<f{s}" if t == "F" else f"<u{s}"))
                      for i, (f, s, t, c) in enumerate(zip(fields, sizes, header["TYPE"].split(), counts))])
    records = np.frombuffer(raw[stop + 1:stop + 1 + n * dtype.itemsize], dtype)
    return np.stack([records[c] for c in "xyz"], axis=1).astype(np.float64)


def pcl_mls(xyz: np.ndarray, radius: float) -> np.ndarray:
    """PCL's MLS smoothing (2nd-order polynomial, Gaussian parameter radius²) of (N, 3) points."""
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.pcd", Path(tmp) / "out.pcd"
        write_pcd(src, xyz)
        subprocess.run(["pcl_mls_smoothing", str(src), str(dst), "-radius", repr(float(radius)),
                        "-sqr_gauss_param", repr(float(radius) ** 2), "-polynomial_order", "2"],
                       check=True, capture_output=True)
        out = read_pcd(dst)
    return out[np.isfinite(out).all(axis=1)]
