"""``pcstream info``: what a file holds, from its header alone (no point is read)."""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from pcstream.io import open_reader
from pcstream.io.pcd import frame_origin

__all__ = ["describe", "format_description"]

# format-specific header facts a reader may put into CloudHeader.meta, shown by `info`
_META_KEYS = ("version", "point_format", "crs_name", "epsg", "vlrs", "evlrs", "data_format",
              "width", "height", "viewpoint", "origin")


def _plain(value: Any) -> Any:
    """JSON-ready form of numpy scalars and arrays."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def describe(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Header facts of one file: format, count, bounds, precision, CRS, attributes, VLRs."""
    with open_reader(path) as reader:
        header = reader.header
    bounds = None if header.bounds is None else {"min": header.bounds[0], "max": header.bounds[1]}
    info: dict[str, Any] = {
        "path": str(path),
        "format": header.format,
        "count": header.count,
        "bounds": bounds,
        "scale": header.scale,
        "offset": header.offset,
        "xyz_dtype": str(header.xyz_dtype),
        "crs_wkt": header.crs_wkt,
        "dims": {name: str(dtype) for name, dtype in header.dims.items()},
    }
    info.update({key: header.meta[key] for key in _META_KEYS if key in header.meta})
    info["sensor"] = frame_origin(header)
    return _plain(info)


def _vlr_line(vlr: Any) -> str:
    if not isinstance(vlr, dict):
        return str(vlr)
    size = f"{vlr['length']} B" if "length" in vlr else ""
    return f"{vlr.get('user_id', '?')}/{vlr.get('record_id', '?')}  {size:>8}  {vlr.get('description', '')}"


def format_description(info: dict[str, Any]) -> str:
    """Human-readable lines for one :func:`describe` result."""
    lines = [f"{info['path']}", f"  format      {info['format']}"]
    for key in ("version", "point_format", "data_format"):
        if key in info:
            lines.append(f"  {key:<11} {info[key]}")
    lines.append(f"  points      {info['count']:,}")
    if info["bounds"] is not None:
        lo, hi = info["bounds"]["min"], info["bounds"]["max"]
        lines.append("  bounds      " + "  ".join(f"{a}=[{l:.6g}, {h:.6g}]" for a, l, h in zip("xyz", lo, hi)))
    if info["scale"] is not None:
        lines.append(f"  scale       {info['scale']}   offset {info['offset']}")
    crs = info.get("crs_name") or ("(WKT)" if info["crs_wkt"] else "none")
    epsg = f"  EPSG:{info['epsg']}" if info.get("epsg") else ""
    lines.append(f"  crs         {crs}{epsg}")
    if info.get("sensor") is not None:
        grid = f"organised {info['width']} x {info['height']}" if info.get("height", 1) > 1 else "one sensor image"
        lines.append(f"  frame       {grid}, sensor at ({', '.join(f'{c:.6g}' for c in info['sensor'])}): "
                     "spacing judged per range")
    for key in ("vlrs", "evlrs"):
        for vlr in info.get(key, []):
            lines.append(f"  {key[:-1]:<11} {_vlr_line(vlr)}")
    lines.append("  attributes  " + (", ".join(f"{k}:{v}" for k, v in info["dims"].items()) or "none"))
    return "\n".join(lines)
