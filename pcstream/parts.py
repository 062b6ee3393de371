"""Procedurally generated CAD-like parts: closed, consistently oriented, unit-sphere meshes.

Training data for the upsampler: a mix of sharp creases, flat faces, fillets and curved
patches. Every part is watertight by construction (each edge is shared by exactly two
faces with opposite orientation), faces point outwards, and the mesh is normalised to the
unit sphere and randomly rotated. One ``seed`` gives one part, bit for bit.

Kinds:

- ``"revolve"``: a random (r, z) profile with straight segments (creases) and smooth curves,
  swept around the z axis (vases, bottles, knobs); the section is usually a circle,
  sometimes a polygon or superellipse; optionally bored through.
- ``"extrude"``: a random star-shaped polygon or superellipse extruded, optionally tapered
  and with a through-hole.
- ``"stack"``: CSG-like unions of coaxial prisms and cylinders (plates, bosses, flanges)
  with an optional counterbored through-hole. Open3D 0.20's ``boolean_union`` /
  ``boolean_difference`` return open, self-intersecting meshes (and nonsense for
  intersections), so these parts are built without mesh booleans.
- ``"box_fillet"``: a box whose edges are filleted or chamfered (the box grown by an
  ellipsoid or octahedron, some radii zero so some edges stay sharp).
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from pcstream._typing import FloatArray, IntArray
from pcstream.meshio import Mesh, normalize_mesh

__all__ = ["PART_KINDS", "procedural_part", "procedural_parts"]

PART_KINDS = ("revolve", "extrude", "stack", "box_fillet")

_ANGLES = 96  # samples around the axis, before corner angles are added
_MIN_GAP = 1e-2  # radians between two angle samples


def procedural_part(kind: str, seed: int) -> Mesh:
    """One random part of ``kind`` (one of :data:`PART_KINDS`): a unit-sphere :class:`Mesh`."""
    if kind not in _BUILDERS:
        raise ValueError(f"kind: expected one of {PART_KINDS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    vertices, faces = _BUILDERS[kind](rng)
    vertices = Rotation.random(rng=rng).apply(vertices)
    return normalize_mesh(Mesh(vertices, _orient_outward(vertices, faces))).mesh


def procedural_parts(count: int, *, seed: int) -> list[Mesh]:
    """``count`` parts cycling through :data:`PART_KINDS`; part ``i`` depends only on ``seed`` and ``i``."""
    if count < 0:
        raise ValueError(f"count: expected a non-negative integer, got {count}")
    seeds = np.random.SeedSequence(seed).spawn(count)
    return [procedural_part(PART_KINDS[i % len(PART_KINDS)], int(s.generate_state(1)[0]))
            for i, s in enumerate(seeds)]


# --- sections: star-shaped closed curves r(theta) about the z axis ---------------------------

def _polygon_corners(rng: np.random.Generator) -> FloatArray:
    """``(C, 2)`` corners ``(angle, radius)`` of a random star-shaped polygon, angles sorted."""
    n = int(rng.integers(3, 9))
    # jitter below 1/4 keeps every gap under pi, so the polygon is star-shaped about the origin
    angles = 2 * np.pi * (np.arange(n) + rng.uniform(-0.15, 0.15, n)) / n + rng.uniform(0, 2 * np.pi)
    return np.column_stack([np.sort(angles % (2 * np.pi)), rng.uniform(0.6, 1.0, n)])


def _polygon_radius(corners: FloatArray, theta: FloatArray) -> FloatArray:
    """Distance from the origin to the polygon boundary along each ray ``theta``."""
    pts = corners[:, 1:2] * np.column_stack([np.cos(corners[:, 0]), np.sin(corners[:, 0])])
    seg = (np.searchsorted(corners[:, 0], theta, side="right") - 1) % len(corners)
    a, b = pts[seg], pts[(seg + 1) % len(corners)]
    d = b - a
    u = np.column_stack([np.cos(theta), np.sin(theta)])
    return (a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0]) / (u[:, 0] * d[:, 1] - u[:, 1] * d[:, 0])


def _random_section(rng: np.random.Generator, shape: str) -> tuple[FloatArray, Callable[[FloatArray], FloatArray]]:
    """Corner angles the grid must contain, and ``r(theta)`` for ``shape`` in circle/polygon/superellipse."""
    if shape == "circle":
        return np.empty(0), lambda theta: np.ones_like(theta)
    if shape == "polygon":
        corners = _polygon_corners(rng)
        return corners[:, 0], lambda theta: _polygon_radius(corners, theta)
    a, b, p = rng.uniform(0.5, 1.0), rng.uniform(0.5, 1.0), rng.uniform(2.0, 6.0)
    return np.empty(0), lambda theta: (np.abs(np.cos(theta) / a) ** p + np.abs(np.sin(theta) / b) ** p) ** (-1 / p)


def _sections(rng: np.random.Generator, shapes: list[str]) -> tuple[FloatArray, FloatArray]:
    """The shared angle grid ``(K,)`` and one radius row per shape ``(len(shapes), K)``."""
    made = [_random_section(rng, s) for s in shapes]
    candidates = np.concatenate([np.concatenate([c for c, _ in made]), np.linspace(0, 2 * np.pi, _ANGLES, endpoint=False)])
    # corners first, then uniform samples; a sample closer than _MIN_GAP to a kept one would make
    # needle faces (a corner it drops is cut by a hair, the section stays a star-shaped polygon)
    theta: list[float] = []
    for angle in candidates:
        if all(abs((angle - kept + np.pi) % (2 * np.pi) - np.pi) >= _MIN_GAP for kept in theta):
            theta.append(float(angle))
    grid = np.sort(np.array(theta))
    return grid, np.array([f(grid) for _, f in made])


# --- profiles: (r, z) sequences turned into meshes -----------------------------------------

def _solid(theta: FloatArray, radii: FloatArray, z: FloatArray, *, bored: bool) -> tuple[FloatArray, IntArray]:
    """Loft loops ``radii[l] * (cos, sin) at z[l]``; closed by a bore (cyclic) or by two caps."""
    n_loops, k = radii.shape
    ring = np.stack([radii * np.cos(theta), radii * np.sin(theta), np.broadcast_to(z[:, None], radii.shape)], axis=-1)
    vertices = ring.reshape(-1, 3)
    idx = np.arange(n_loops * k).reshape(n_loops, k)
    nxt = np.roll(idx, -1, axis=1)
    strips = n_loops if bored else n_loops - 1
    a, b = idx[:strips], nxt[:strips]
    c, d = np.roll(nxt, -1, axis=0)[:strips], np.roll(idx, -1, axis=0)[:strips]
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    if not bored:
        poles = np.array([[0.0, 0.0, z[0]], [0.0, 0.0, z[-1]]])
        p0, p1 = len(vertices), len(vertices) + 1
        faces += [np.column_stack([np.full(k, p0), nxt[0], idx[0]]),
                  np.column_stack([np.full(k, p1), idx[-1], nxt[-1]])]
        vertices = np.concatenate([vertices, poles])
    return vertices, np.concatenate(faces)


def _revolve_profile(rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """``(r, z)`` from bottom to top: straight runs (creases), smooth S-curves and bellies, shoulders."""
    n = int(rng.integers(3, 7))
    z_ctrl = np.cumsum(rng.uniform(0.2, 1.0, n + 1)) - 0.2
    r_ctrl = rng.uniform(0.25, 1.0, n + 1)
    r, z = [r_ctrl[:1]], [z_ctrl[:1]]
    for i in range(n):
        # a shoulder at either end would overlap the end cap or the bore's ring
        kind = rng.choice(["line", "curve", "shoulder"] if 0 < i < n - 1 else ["line", "curve"])
        start = r_ctrl[i + 1] if kind == "shoulder" else r[-1][-1]
        if kind == "shoulder":  # a horizontal step out or in, then a straight run up
            r.append(r_ctrl[i + 1:i + 2])
            z.append(z_ctrl[i:i + 1])
        t = np.linspace(0, 1, 13)[1:] if kind == "curve" else np.ones(1)
        bulge = rng.uniform(-0.2, 0.2) * np.sin(np.pi * t) if kind == "curve" else 0.0
        radius = start + (r_ctrl[i + 1] - start) * (1 - np.cos(np.pi * t)) / 2 + bulge
        r.append(np.maximum(radius, 0.1))
        z.append(z_ctrl[i] + (z_ctrl[i + 1] - z_ctrl[i]) * t)
    return np.concatenate(r), np.concatenate(z)


def _build_revolve(rng: np.random.Generator) -> tuple[FloatArray, IntArray]:
    shape = str(rng.choice(["circle", "circle", "polygon", "superellipse"]))
    theta, (section,) = _sections(rng, [shape])
    r, z = _revolve_profile(rng)
    if rng.random() < 0.3:
        hole = rng.uniform(0.3, 0.7) * r.min() * section.min()
        radii = np.concatenate([r[:, None] * section, np.full((2, len(theta)), hole)])
        return _solid(theta, radii, np.concatenate([z, [z[-1], z[0]]]), bored=True)
    return _solid(theta, r[:, None] * section, z, bored=False)


def _build_extrude(rng: np.random.Generator) -> tuple[FloatArray, IntArray]:
    theta, (section,) = _sections(rng, [str(rng.choice(["polygon", "polygon", "superellipse"]))])
    height = rng.uniform(0.2, 2.0)
    top = section * (rng.uniform(0.6, 1.0) if rng.random() < 0.3 else 1.0)
    if rng.random() < 0.5:
        hole = rng.uniform(0.2, 0.6) * (top if rng.random() < 0.5 else np.full_like(top, top.min()))
        return _solid(theta, np.stack([section, top, hole, hole]), np.array([0, height, height, 0]), bored=True)
    return _solid(theta, np.stack([section, top]), np.array([0.0, height]), bored=False)


def _build_stack(rng: np.random.Generator) -> tuple[FloatArray, IntArray]:
    """Levels of coaxial prisms/cylinders; each level lies wholly inside or outside the one below."""
    n = int(rng.integers(2, 5))
    theta, shapes = _sections(rng, [str(rng.choice(["polygon", "circle", "superellipse"])) for _ in range(n)])
    levels = [shapes[0]]
    for s in shapes[1:]:
        ratio = levels[-1] / s
        grow = rng.random() < 0.3
        levels.append(s * (ratio.max() * rng.uniform(1.15, 1.5) if grow else ratio.min() * rng.uniform(0.45, 0.85)))
    tops = np.cumsum(rng.uniform(0.15, 0.8, n))
    radii, z = np.repeat(np.array(levels), 2, axis=0), np.column_stack([np.r_[0, tops[:-1]], tops]).reshape(-1)
    if rng.random() < 0.6:
        bore = rng.uniform(0.2, 0.6) * radii.min()
        wide = bore * rng.uniform(1.0, 1.6) if bore * 1.6 < 0.9 * radii.min() else bore
        depth = tops[-1] - rng.uniform(0.1, 0.5) * (tops[-1] - tops[0])
        hole = np.array([wide, wide, bore, bore] if wide > bore else [bore, bore])
        hole_z = np.array([tops[-1], depth, depth, 0.0] if wide > bore else [tops[-1], 0.0])
        radii = np.concatenate([radii, np.repeat(hole[:, None], len(theta), axis=1)])
        return _solid(theta, radii, np.concatenate([z, hole_z]), bored=True)
    return _solid(theta, radii, z, bored=False)


def _build_box_fillet(rng: np.random.Generator) -> tuple[FloatArray, IntArray]:
    """A grid on the grown box, mapped onto box ⊕ (ellipsoid or octahedron) by ``core + r * e * |e|_inf / |e|``."""
    half = rng.uniform(0.3, 1.0, 3)
    radius = rng.uniform(0.05, 0.4, 3) * half.min() * (rng.random(3) < 0.75)
    chamfer = rng.random() < 0.3
    steps = 1 if chamfer else 6
    axes = [np.unique(np.concatenate([np.linspace(-h - r, -h, steps + 1), np.linspace(-h, h, 5),
                                      np.linspace(h, h + r, steps + 1)])) for h, r in zip(half, radius)]
    vertices, quads = _box_grid(axes)
    core = np.clip(vertices, -half, half)
    e = np.divide(vertices - core, radius, out=np.zeros_like(vertices), where=radius > 0)
    norm = np.abs(e).sum(axis=1) if chamfer else np.linalg.norm(e, axis=1)
    factor = np.divide(np.abs(e).max(axis=1), norm, out=np.ones(len(e)), where=norm > 0)
    vertices = core + radius * e * factor[:, None]
    return vertices, _split_quads(vertices, quads)


def _split_quads(vertices: FloatArray, quads: IntArray) -> IntArray:
    """Two triangles per quad ``(a, b, c, d)``, cut along the diagonal whose smaller triangle is larger.

    The mapping makes three corners of some quads collinear; the other diagonal avoids a
    zero-area triangle there.
    """
    def area(i: int, j: int, k: int) -> FloatArray:
        p, q, r = (vertices[quads[:, n]] for n in (i, j, k))
        return np.linalg.norm(np.cross(q - p, r - p), axis=1)

    use_ac = np.minimum(area(0, 1, 2), area(0, 2, 3)) >= np.minimum(area(0, 1, 3), area(1, 2, 3))
    ac = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    bd = np.concatenate([quads[:, [0, 1, 3]], quads[:, [1, 2, 3]]])
    return np.where(np.tile(use_ac, 2)[:, None], ac, bd)


def _box_grid(axes: list[FloatArray]) -> tuple[FloatArray, IntArray]:
    """The surface of the tensor grid ``axes[0] x axes[1] x axes[2]``: shared vertices, outward quads."""
    shape = tuple(len(a) for a in axes)
    faces = []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        iu, iv = np.meshgrid(np.arange(shape[u]), np.arange(shape[v]), indexing="ij")
        for side, flip in ((0, True), (shape[axis] - 1, False)):
            ijk = np.empty(iu.shape + (3,), dtype=np.int64)
            ijk[..., axis], ijk[..., u], ijk[..., v] = side, iu, iv
            key = np.ravel_multi_index(tuple(np.moveaxis(ijk, -1, 0)), shape)
            quads = np.stack([key[:-1, :-1], key[1:, :-1], key[1:, 1:], key[:-1, 1:]], -1).reshape(-1, 4)
            faces.append(quads[:, ::-1] if flip else quads)
    used, compact = np.unique(np.concatenate(faces), return_inverse=True)
    grid = np.stack(np.unravel_index(used, shape), axis=1)
    vertices = np.column_stack([axes[i][grid[:, i]] for i in range(3)])
    return vertices, compact.reshape(-1, 4)


def _orient_outward(vertices: FloatArray, faces: IntArray) -> IntArray:
    """``faces``, reversed if needed so the enclosed signed volume is positive."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    return faces if volume > 0 else faces[:, ::-1].copy()


_BUILDERS = {"revolve": _build_revolve, "extrude": _build_extrude, "stack": _build_stack,
             "box_fillet": _build_box_fillet}
