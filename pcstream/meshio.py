"""Triangle meshes for ground truth: the :class:`Mesh` type, reading and writing PLY/OFF/OBJ/STL.

``Mesh.vertices: (V, 3) float64`` in the file's units, ``Mesh.faces: (F, 3) int64`` indices
into ``vertices``. Polygons are fan-triangulated; vertices that are exact duplicates of an
earlier one (STL stores every corner, OBJ readers split them by normal) are merged.

OFF and OBJ are parsed here: Open3D 0.20 reads OBJ files with several objects wrongly
(``rabbit.obj`` loses its quads) and can hang on an OFF header followed by comments; its
tensor reader also rounds vertices to float32. PLY and STL go through Open3D's legacy reader.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pcstream._typing import FloatArray, IntArray, PathLikeStr, as_points
from pcstream.files import create_temporary
from pcstream.errors import FormatError, InputError
from pcstream.extras import load

__all__ = ["Mesh", "Normalized", "MESH_SUFFIXES", "as_mesh", "load_mesh", "save_mesh", "check_mesh_path",
           "normalize_mesh"]

MESH_SUFFIXES = (".ply", ".off", ".obj", ".stl")


class Mesh(NamedTuple):
    """``vertices: (V, 3) float64``; ``faces: (F, 3) int64`` indices into ``vertices``."""

    vertices: FloatArray
    faces: IntArray


class Normalized(NamedTuple):
    """A mesh moved into the unit sphere: ``mesh.vertices = (original - centre) / scale``."""

    mesh: Mesh
    centre: FloatArray
    scale: float


def as_mesh(name: str, value: object) -> Mesh:
    """Coerce a :class:`Mesh` or a ``(vertices, faces)`` pair, or raise ``ValueError`` naming ``name``."""
    if not isinstance(value, tuple) or len(value) != 2:
        raise ValueError(f"{name}: expected a Mesh or a (vertices, faces) pair, got {type(value).__name__}")
    vertices = as_points(f"{name}.vertices", value[0], allow_empty=False)
    faces = np.asarray(value[1])
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name}.faces: expected a non-empty (F, 3) integer array, got {faces.dtype} {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{name}.faces: indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")
    if not np.isfinite(vertices).all():
        raise ValueError(f"{name}.vertices: contains NaN or infinite coordinates")
    return Mesh(vertices, faces.astype(np.int64))


def normalize_mesh(mesh: Mesh) -> Normalized:
    """Move ``mesh`` so its bounding-box centre is the origin and its farthest vertex is at radius 1.

    ``centre: (3,) float64`` and ``scale`` (the original farthest-vertex radius) in the
    input's units; ``mesh.vertices * scale + centre`` gives the original vertices back.
    """
    mesh = as_mesh("mesh", mesh)
    centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    scale = float(np.linalg.norm(mesh.vertices - centre, axis=1).max())
    if scale == 0:
        raise ValueError("mesh: all vertices coincide; it cannot be normalised")
    return Normalized(Mesh((mesh.vertices - centre) / scale, mesh.faces), centre, scale)


def load_mesh(path: PathLikeStr) -> Mesh:
    """Read a triangle mesh from a ``.ply``, ``.off``, ``.obj`` or ``.stl`` file.

    Raises :class:`InputError` for a missing file or unknown extension and
    :class:`FormatError` for a file whose content is not a usable mesh.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{path}: unknown mesh extension {suffix or '(none)'!r}; known: {', '.join(MESH_SUFFIXES)}")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        if suffix == ".off":
            vertices, polygons = _parse_off(path.read_text(errors="replace"))
        elif suffix == ".obj":
            vertices, polygons = _parse_obj(path.read_text(errors="replace"))
        else:
            vertices, polygons = _read_open3d(path)
        return as_mesh("mesh", _merge_duplicates(vertices, _triangulate(polygons, len(vertices))))
    except (ValueError, IndexError) as exc:
        raise FormatError(f"{path}: not a readable {suffix[1:].upper()} mesh: {exc}") from exc


def check_mesh_path(path: PathLikeStr) -> Path:
    """``path`` as a Path, or :class:`InputError` when its extension is no mesh format written here."""
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unknown mesh extension; known: {', '.join(MESH_SUFFIXES)}")
    return path


def save_mesh(path: PathLikeStr, mesh: Mesh) -> None:
    """Write ``mesh`` to ``path`` (format from the extension, binary where the format has it)."""
    o3d = load("open3d", "reading and writing meshes")
    mesh = as_mesh("mesh", mesh)
    path = check_mesh_path(path)
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                       o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    if path.suffix.lower() == ".stl":
        legacy.compute_triangle_normals()
    fd, tmp = create_temporary(path, suffix=f".partial{path.suffix}")  # open3d picks the format by suffix
    os.close(fd)
    try:
        if not o3d.io.write_triangle_mesh(tmp, legacy, write_ascii=path.suffix.lower() == ".off"):
            raise InputError(f"{path}: could not write the mesh")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _content_lines(text: str) -> list[list[str]]:
    """Whitespace-split lines with ``#`` comments and blank lines removed."""
    return [words for line in text.splitlines() if (words := line.split("#", 1)[0].split())]


def _parse_off(text: str) -> tuple[FloatArray, list[list[int]]]:
    lines = _content_lines(text)
    if not lines or not lines[0][0].endswith("OFF"):
        raise ValueError("the first line is not an OFF header")
    counts = lines[0][1:] or lines[1]
    body = lines[1:] if lines[0][1:] else lines[2:]
    n_vertices, n_faces = int(counts[0]), int(counts[1])
    if len(body) < n_vertices + n_faces:
        raise ValueError(f"the header promises {n_vertices} vertices and {n_faces} faces, the file has {len(body)} lines")
    vertices = np.array([[float(w) for w in words[:3]] for words in body[:n_vertices]], dtype=np.float64)
    polygons = [[int(w) for w in words[1:1 + int(words[0])]] for words in body[n_vertices:n_vertices + n_faces]]
    return vertices.reshape(-1, 3), polygons


def _parse_obj(text: str) -> tuple[FloatArray, list[list[int]]]:
    lines = _content_lines(text)
    vertices = np.array([[float(w) for w in words[1:4]] for words in lines if words[0] == "v"], dtype=np.float64)
    polygons: list[list[int]] = []
    seen = 0
    for words in lines:
        if words[0] == "v":
            seen += 1
        elif words[0] == "f":
            # OBJ indices are 1-based; negative ones count back from the last vertex read so far
            indices = [int(w.split("/")[0]) for w in words[1:]]
            polygons.append([i - 1 if i > 0 else seen + i for i in indices])
    return vertices.reshape(-1, 3), polygons


def _read_open3d(path: Path) -> tuple[FloatArray, list[list[int]]]:
    o3d = load("open3d", "reading and writing meshes")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        legacy = o3d.io.read_triangle_mesh(path)
    vertices = np.asarray(legacy.vertices, dtype=np.float64)
    faces = np.asarray(legacy.triangles, dtype=np.int64)
    if len(faces) == 0:
        raise ValueError("no triangles found")
    return vertices, faces.tolist()


def _triangulate(polygons: list[list[int]], n_vertices: int) -> IntArray:
    """Fan-triangulate polygons ``(a, b, c, d, ...)`` into ``(a, b, c), (a, c, d), ...``."""
    triangles = [(poly[0], poly[i], poly[i + 1]) for poly in polygons for i in range(1, len(poly) - 1)]
    faces = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise ValueError("no faces found")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise ValueError(f"face indices outside [0, {n_vertices})")
    return faces


def _merge_duplicates(vertices: FloatArray, faces: IntArray) -> tuple[FloatArray, IntArray]:
    """Merge exactly equal vertices, keeping first-occurrence order."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return vertices[first[order]], rank[inverse.reshape(-1)][faces]
