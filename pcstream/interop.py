"""Points in the kinds users hold them: an ``(N, 3)`` array, a laspy ``LasData``, an Open3D
``PointCloud`` (legacy ``open3d.geometry`` or tensor ``open3d.t.geometry``), or a file path.

:func:`points_of` reads any of them into :class:`GivenPoints` (``xyz: (N, 3) float64`` and
the object it came from); its methods build the result in the kind that was given:
:meth:`~GivenPoints.subset` (a kept subset, attributes kept), :meth:`~GivenPoints.moved`
(the same points at new coordinates) and :meth:`~GivenPoints.extended` (the inputs, then new
points that take their attributes from the nearest input); :meth:`~GivenPoints.attributes`
and :meth:`~GivenPoints.quantisation` give what a writer needs. A path gives and gets
back an ``(N, 3)`` array. Neither laspy nor Open3D is imported unless such an object is passed.
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pcstream._typing import BoolArray, FloatArray, as_points
from pcstream.extras import load

__all__ = ["GivenPoints", "points_of", "Kind"]

Kind = Literal["numpy", "laspy", "open3d", "open3d.t"]


def _las(header: Any, points: Any) -> Any:
    """A LasData of ``points`` under a copy of ``header``, its count and bounds updated."""
    import laspy

    las = laspy.LasData(copy.deepcopy(header), points)
    las.update_header()
    return las


def _kind(value: object) -> Kind | None:
    module = type(value).__module__ or ""
    if module.startswith("laspy") and hasattr(value, "points") and hasattr(value, "header"):
        return "laspy"
    if module.startswith("open3d") and type(value).__name__ == "PointCloud":
        return "open3d.t" if ".t." in f"{module}." else "open3d"
    return None


def _refuse_lazy_array(name: str, value: object) -> None:
    if hasattr(value, "__dask_graph__"):
        raise TypeError(f"{name}: a dask array would be computed whole in memory here; call .compute() "
                        "yourself if it fits, or write it to a file and use pcstream.run for out-of-core work")


@dataclass(frozen=True)
class GivenPoints:
    """``xyz: (N, 3) float64`` of ``source``, an object of kind ``kind``."""

    xyz: FloatArray
    kind: Kind
    source: Any

    def attributes(self) -> dict[str, np.ndarray]:
        """The per-point attributes ``source`` carries, by pcstream's names: LAS dimensions as
        they are; Open3D's ``colors`` as ``red``/``green``/``blue`` (uint8 when they are whole
        multiples of 1/255, as Open3D reads 8-bit colour, else uint16) and ``normals`` as
        ``nx``/``ny``/``nz``; other tensor attributes by their own names; none for an array."""
        if self.kind == "numpy":
            return {}
        if self.kind == "laspy":
            return {name: np.asarray(self.source[name]) for name in self.source.point_format.dimension_names
                    if name not in ("X", "Y", "Z")}
        if self.kind == "open3d.t":
            values = {name: self.source.point[name].numpy() for name in self.source.point if name != "positions"}
        else:
            values = {name: np.asarray(getattr(self.source, name)) for name in ("colors", "normals")
                      if len(getattr(self.source, name))}
        out: dict[str, np.ndarray] = {}
        for name, value in values.items():
            if name == "colors":
                out.update(zip(("red", "green", "blue"), _colour_channels(value)))
            elif name == "normals":
                out.update(zip(("nx", "ny", "nz"), np.asarray(value, np.float64).T))
            else:
                out[name] = value[:, 0] if value.ndim == 2 and value.shape[1] == 1 else value
        return out

    def quantisation(self) -> dict[str, Any]:
        """A LasData's ``scale``, ``offset`` and ``crs_wkt`` (the :class:`CloudHeader` fields
        that write its coordinates as they are); empty for other kinds."""
        if self.kind != "laspy":
            return {}
        header = self.source.header
        crs = header.parse_crs()
        return {"scale": np.array(header.scales, np.float64), "offset": np.array(header.offsets, np.float64),
                "crs_wkt": None if crs is None else crs.to_wkt()}

    def subset(self, keep: BoolArray) -> Any:
        """The points where ``keep: (N,) bool`` is True, attributes and all, as ``kind``."""
        if self.kind == "laspy":
            return _las(self.source.header, self.source.points[keep])
        if self.kind == "open3d":
            return self.source.select_by_index(np.flatnonzero(keep).tolist())
        if self.kind == "open3d.t":
            o3d = load("open3d", "Open3D point clouds")
            return self.source.select_by_mask(o3d.core.Tensor(np.ascontiguousarray(keep)))
        return self.xyz[keep]

    def moved(self, xyz: FloatArray) -> Any:
        """The same points, row for row, at ``xyz: (N, 3)``, as ``kind`` (LAS coordinates are
        quantised to the file's scale)."""
        return self._with_rows(np.arange(len(self.xyz)), xyz)

    def extended(self, xyz: FloatArray) -> Any:
        """``xyz: (M, 3)``, whose first N rows are the inputs and the rest new points, as
        ``kind``: the inputs keep their attributes, each new point copies its nearest input's
        (a LAS point also gets the ``synthetic`` flag)."""
        from scipy.spatial import cKDTree

        n = len(self.xyz)
        rows = np.arange(len(xyz))
        if len(xyz) > n:
            rows[n:] = cKDTree(self.xyz).query(xyz[n:], k=1)[1]
        result = self._with_rows(rows, xyz)
        if self.kind == "laspy" and len(xyz) > n:
            result.synthetic[n:] = 1
        return result

    def _with_rows(self, rows: np.ndarray, xyz: FloatArray) -> Any:
        """Points whose attributes are those of input rows ``rows: (M,)``, at ``xyz: (M, 3)``."""
        if self.kind == "laspy":
            las = _las(self.source.header, self.source.points[rows])
            las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
            las.update_header()
            return las
        if self.kind == "open3d":
            o3d = load("open3d", "Open3D point clouds")
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz)))
            for name in ("colors", "normals"):
                values = np.asarray(getattr(self.source, name))
                if len(values):
                    setattr(cloud, name, o3d.utility.Vector3dVector(np.ascontiguousarray(values[rows])))
            return cloud
        if self.kind == "open3d.t":
            o3d = load("open3d", "Open3D point clouds")
            positions = self.source.point.positions
            cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz.astype(positions.numpy().dtype), device=positions.device))
            for name in self.source.point:
                if name != "positions":
                    cloud.point[name] = o3d.core.Tensor(self.source.point[name].numpy()[rows])
            return cloud
        return np.ascontiguousarray(xyz)


def _colour_channels(colors: np.ndarray) -> np.ndarray:
    """(3, N) integer channels of Open3D colours: (N, 3) floats in [0, 1], or integers as they are."""
    if colors.dtype.kind in "ui":
        return colors.T
    eight = np.clip(colors, 0, 1) * 255
    if np.array_equal(eight, np.round(eight)):
        return np.round(eight).astype(np.uint8).T
    return np.round(np.clip(colors, 0, 1) * 65535).astype(np.uint16).T


def points_of(name: str, value: object) -> GivenPoints:
    """``value`` (an array-like of shape (N, 3), LasData, Open3D PointCloud or path) as
    :class:`GivenPoints`; ``TypeError`` / ``ValueError`` naming ``name`` for anything else,
    or for no points at all."""
    given = _given(name, value)
    if not len(given.xyz):
        raise ValueError(f"{name}: expected at least one point, got an empty {type(value).__name__}")
    return given


def _given(name: str, value: object) -> GivenPoints:
    if isinstance(value, (str, os.PathLike)):
        from pcstream.io import read_coordinates

        return GivenPoints(read_coordinates(value), "numpy", value)
    kind = _kind(value)
    if kind == "laspy":
        las: Any = value
        if "X" not in las.point_format.dimension_names:
            raise ValueError(f"{name}: this LasData's point format has no X/Y/Z dimensions")
        xyz = np.column_stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64),
                               np.asarray(las.z, np.float64)]) if len(las.points) else np.empty((0, 3))
        return GivenPoints(xyz, kind, las)
    if kind == "open3d":
        return GivenPoints(np.asarray(value.points, dtype=np.float64).reshape(-1, 3), kind, value)  # type: ignore[attr-defined]
    if kind == "open3d.t":
        cloud: Any = value
        if "positions" not in cloud.point:
            return GivenPoints(np.empty((0, 3)), kind, cloud)
        return GivenPoints(cloud.point.positions.numpy().astype(np.float64).reshape(-1, 3), kind, cloud)
    _refuse_lazy_array(name, value)
    if not isinstance(value, np.ndarray) and not hasattr(value, "__array__") and not isinstance(value, (list, tuple)):
        raise TypeError(f"{name}: expected an (N, 3) array, a laspy.LasData, an open3d PointCloud or a path, "
                        f"got {type(value).__name__}")
    return GivenPoints(as_points(name, value), "numpy", value)
