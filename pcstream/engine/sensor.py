"""Where the scanner stood: the origin that range-aware stages measure each point's range from.

A single sensor frame (a depth camera's image, one terrestrial scanner station) samples
surfaces at a fixed angular step, so its spacing grows with range. Judged against one
spacing for the whole frame, its far part looks sparse, hence noisy: TPDn removed 98.7 %
of the farthest quartile of ``table_scene_mug_stereo_textured.pcd`` that way
(``benchmarks/denoise_real.py``). With a sensor origin the engine also measures the
dataset's angular spacing (the median nearest-neighbour distance over range, radians),
TPDn expects that times each point's range, and the halo is sized for the farthest
point's spacing.

``sensor_origin`` (``--sensor-origin``): ``auto`` (default) takes the ``VIEWPOINT`` of a
PCD cloud that is one sensor image (organised, HEIGHT > 1, by the format's definition, or
pcstream's output from one: ``pcstream.io.pcd.frame_origin``) when every input is one and
they share it; ``none``: one spacing for the whole dataset; ``X,Y,Z``: a
position in the inputs' coordinates.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from pcstream.errors import InputError
from pcstream.io.pcd import frame_origin
from pcstream.io.points import CloudHeader

__all__ = ["SENSOR_MODES", "Sensor", "parse_sensor_origin", "resolve_sensor", "range_reach"]

log = logging.getLogger("pcstream")

SENSOR_MODES = ("auto", "none")
Sensor = tuple[float, float, float]  # (x, y, z) in the inputs' coordinates


def parse_sensor_origin(value: object) -> str | Sensor:
    """``"auto"``, ``"none"`` or an (x, y, z) of finite numbers, from the option's text
    (``"X,Y,Z"``) or a TOML list; an :class:`InputError` naming the option otherwise."""
    if isinstance(value, str) and value.strip().lower() in SENSOR_MODES:
        return value.strip().lower()
    parts = value.split(",") if isinstance(value, str) else value
    try:
        xyz = tuple(float(p) for p in parts)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        xyz = ()
    if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz):
        raise InputError(f"sensor_origin: expected 'auto', 'none' or X,Y,Z (three finite numbers), got {value!r}")
    return (xyz[0], xyz[1], xyz[2])


def resolve_sensor(option: object, paths: Sequence[str], headers: Sequence[CloudHeader]) -> Sensor | None:
    """The run's sensor origin under ``option`` (see the module docstring), for the inputs
    ``paths`` with their ``headers``; None: one spacing for the whole dataset."""
    mode = parse_sensor_origin(option)
    if mode == "none":
        return None
    if not isinstance(mode, str):
        return mode
    origins = [frame_origin(h) for h in headers]
    if all(o is None for o in origins):
        return None
    if any(o is None for o in origins) or len(set(origins)) > 1:
        log.warning("%s: the inputs are not all organised frames from one viewpoint, so each point's spacing is "
                    "judged against one spacing for the whole dataset; give --sensor-origin X,Y,Z for one "
                    "sensor, or run the frames one at a time", paths[0])
        return None
    return origins[0]


def range_reach(sensor: Sensor | None, points: np.ndarray, lo: Sequence[float], hi: Sequence[float]) -> float:
    """How many times the spacing of the sample ``points`` ((S, 3)) the farthest corner of the
    bounds (``lo``, ``hi``) may need: its range over the sample's median range (1 without a
    sensor or a sample; spacing grows in proportion to range; points at the sensor do not count)."""
    if sensor is None or not len(points):
        return 1.0
    origin = np.asarray(sensor, dtype=np.float64)
    ranges = np.linalg.norm(points - origin, axis=1)
    if not (ranges > 0).any():
        return 1.0
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    far = float(np.linalg.norm(corners - origin, axis=1).max())
    return max(far / float(np.median(ranges[ranges > 0])), 1.0)
