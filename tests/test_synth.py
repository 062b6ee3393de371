"""pcstream.meshio, pcstream.parts and pcstream.synth: loading, procedural parts, the protocol."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pcstream.errors import FormatError, InputError
from pcstream.meshio import Mesh, load_mesh, normalize_mesh, save_mesh
from pcstream.metrics import nnd_cv, p2f_distances
from pcstream.parts import PART_KINDS, procedural_part, procedural_parts
from pcstream.synth import (BENCHMARK_LEVELS, Level, add_noise, add_outliers, far_outliers, make_case,
                            poisson_disk, random_surface, sample_input, write_benchmark_set)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MESH_FILES = sorted(p for p in (DATA / "meshes").glob("*/*") if p.suffix in (".off", ".ply", ".obj"))
needs_data = pytest.mark.skipif(not MESH_FILES, reason=f"shared test data missing: {DATA / 'meshes'}")

TETRA = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
             np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))


def closed_and_oriented(mesh: Mesh) -> bool:
    """Every directed edge appears once and its reverse once: closed, manifold, consistently oriented."""
    f = mesh.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    keys = edges[:, 0] * len(mesh.vertices) + edges[:, 1]
    reverse = edges[:, 1] * len(mesh.vertices) + edges[:, 0]
    return len(np.unique(keys)) == len(keys) and bool(np.isin(reverse, keys).all())


def signed_volume(mesh: Mesh) -> float:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


# --- meshio --------------------------------------------------------------------------------

@needs_data
@pytest.mark.parametrize("path", MESH_FILES, ids=lambda p: p.name)
def test_load_shared_meshes(path: Path) -> None:
    mesh = load_mesh(path)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)
    if path.suffix == ".off":
        words = path.read_text().split()
        assert (len(mesh.vertices), len(mesh.faces)) == (int(words[1]), int(words[2]))
        assert np.array_equal(mesh.vertices[0], [float(w) for w in words[4:7]])


def test_rabbit_obj_keeps_its_polygons(shared) -> None:  # type: ignore[no-untyped-def]
    path = shared("meshes", "misc", "rabbit.obj")
    lines = [line.split() for line in path.read_text().splitlines()]
    n_triangles = sum(len(w) - 3 for w in lines if w and w[0] == "f")
    mesh = load_mesh(path)
    assert len(mesh.faces) == n_triangles == 1252
    assert len(mesh.vertices) == sum(1 for w in lines if w and w[0] == "v")


def test_off_odd_headers(tmp_path: Path) -> None:
    text = "OFF 5 2 0 # counts on the header line\n# a comment\n\n0 0 0\n1 0 0\n1 1 0\n0 1 0 # c\n9 9 9\n4 0 1 2 3\n3 0 1 4 255 0 0\n"
    (tmp_path / "a.off").write_text(text)
    mesh = load_mesh(tmp_path / "a.off")
    assert np.array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4]])
    assert np.array_equal(mesh.vertices[4], [9, 9, 9])
    (tmp_path / "b.off").write_text("OFF\n# made by hand\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 1 2 3\n")
    assert np.array_equal(load_mesh(tmp_path / "b.off").faces, [[1, 2, 3]])


def test_obj_indices(tmp_path: Path) -> None:
    (tmp_path / "a.obj").write_text("o x\nv 0 0 0\nv 1 0 0\nvn 0 0 1\nv 0 1 0\nf 1//1 2//1 3//1\nv 1 1 0\nf -4/1/1 -1 -2\n")
    mesh = load_mesh(tmp_path / "a.obj")
    assert np.array_equal(mesh.faces, [[0, 1, 2], [0, 3, 2]])
    assert np.array_equal(mesh.vertices[3], [1, 1, 0])


@pytest.mark.parametrize("suffix", [".ply", ".off", ".obj"])
def test_save_load_round_trip(tmp_path: Path, suffix: str) -> None:
    mesh = procedural_part("stack", 3)
    save_mesh(tmp_path / f"m{suffix}", mesh)
    back = load_mesh(tmp_path / f"m{suffix}")
    assert np.array_equal(back.faces, mesh.faces)
    tolerance = 0 if suffix == ".ply" else 1e-5  # OFF/OBJ are written as decimal text
    assert np.abs(back.vertices - mesh.vertices).max() <= tolerance


def test_stl_merges_corners(tmp_path: Path) -> None:
    save_mesh(tmp_path / "t.stl", TETRA)
    back = load_mesh(tmp_path / "t.stl")
    assert len(back.vertices) == 4 and len(back.faces) == 4
    triangles = {tuple(sorted(map(tuple, back.vertices[f].tolist()))) for f in back.faces}
    assert triangles == {tuple(sorted(map(tuple, TETRA.vertices[f].tolist()))) for f in TETRA.faces}


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        load_mesh(tmp_path / "missing.off")
    (tmp_path / "a.xyz").write_text("0 0 0\n")
    with pytest.raises(InputError, match="unknown mesh extension"):
        load_mesh(tmp_path / "a.xyz")
    for name, text in (("bad.off", "COFFEE\n"), ("short.off", "OFF\n3 1 0\n0 0 0\n"), ("idx.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
                       ("bad.ply", "garbage\n"), ("empty.obj", "# nothing\n")):
        (tmp_path / name).write_text(text)
        with pytest.raises(FormatError) as info:
            load_mesh(tmp_path / name)
        assert str(info.value).startswith(str(tmp_path / name))


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(3, 40), st.just(3)), elements=st.floats(-1e6, 1e6)))
def test_normalize_mesh_property(vertices: np.ndarray) -> None:
    if np.ptp(vertices, axis=0).max() < 1e-3:
        return
    unit, centre, scale = normalize_mesh(Mesh(vertices, np.array([[0, 1, 2]])))
    assert np.isclose(np.linalg.norm(unit.vertices, axis=1).max(), 1.0, rtol=1e-12)
    assert np.allclose(unit.vertices.min(axis=0) + unit.vertices.max(axis=0), 0, atol=1e-12)
    assert np.allclose(unit.vertices * scale + centre, vertices, rtol=1e-12, atol=1e-9 * scale)


# --- procedural parts ----------------------------------------------------------------------

@pytest.mark.parametrize("kind", PART_KINDS)
def test_parts_closed_outward_unit(kind: str) -> None:
    for seed in range(12):
        mesh = procedural_part(kind, seed)
        assert closed_and_oriented(mesh), (kind, seed)
        assert signed_volume(mesh) > 0.05
        assert np.isclose(np.linalg.norm(mesh.vertices, axis=1).max(), 1.0)
        assert np.allclose(mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0), 0, atol=1e-12)
        a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
        assert np.linalg.norm(np.cross(b - a, c - a), axis=1).min() > 1e-9


@pytest.mark.parametrize("kind", PART_KINDS)
def test_parts_normals_point_out(kind: str) -> None:
    """A hair off each face along its normal is outside the solid, a hair against it inside."""
    mesh = procedural_part(kind, 7)
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    area = np.linalg.norm(normal, axis=1)
    big = area > 1e-3
    centre, normal = ((a + b + c) / 3)[big], (normal / area[:, None])[big]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    outside = scene.compute_occupancy((centre + 1e-3 * normal).astype(np.float32)).numpy()
    inside = scene.compute_occupancy((centre - 1e-3 * normal).astype(np.float32)).numpy()
    assert (outside == 0).mean() > 0.99 and (inside == 1).mean() > 0.99


def test_parts_deterministic_and_varied() -> None:
    first, again = procedural_parts(8, seed=5), procedural_parts(8, seed=5)
    assert all(np.array_equal(m.vertices, n.vertices) and np.array_equal(m.faces, n.faces) for m, n in zip(first, again))
    assert all(np.array_equal(m.vertices, n.vertices) for m, n in zip(first[:3], procedural_parts(3, seed=5)))
    other = procedural_parts(8, seed=6)
    assert not any(m.vertices.shape == n.vertices.shape and np.allclose(m.vertices, n.vertices) for m, n in zip(first, other))
    assert procedural_parts(0, seed=1) == []
    with pytest.raises(ValueError, match="kind"):
        procedural_part("teapot", 0)


# --- sampling ------------------------------------------------------------------------------

def test_poisson_disk_deterministic_on_surface_and_even() -> None:
    mesh = procedural_part("revolve", 2)
    points = poisson_disk(mesh, 2048, seed=1)
    assert points.shape == (2048, 3) and points.dtype == np.float64
    assert np.array_equal(points, poisson_disk(mesh, 2048, seed=1))
    assert not np.array_equal(points, poisson_disk(mesh, 2048, seed=2))
    assert p2f_distances(points, mesh).max() < 1e-9
    assert nnd_cv(points) < 0.7 * nnd_cv(random_surface(mesh, 2048, seed=1))


def _random_surface_naive(mesh: Mesh, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tri = mesh.vertices[mesh.faces]
    areas = [np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0])) for t in tri]
    total = sum(areas)
    u, r1, r2 = rng.random(n), np.sqrt(rng.random(n)), rng.random(n)
    out = np.empty((n, 3))
    for i in range(n):
        running, face = 0.0, len(areas) - 1
        for j, area in enumerate(areas):
            running += area
            if u[i] * total < running:
                face = j
                break
        a, b, c = tri[face]
        out[i] = (1 - r1[i]) * a + r1[i] * (1 - r2[i]) * b + r1[i] * r2[i] * c
    return out


def test_random_surface_matches_naive_twin() -> None:
    mesh = procedural_part("extrude", 1)
    assert np.allclose(random_surface(mesh, 300, seed=4), _random_surface_naive(mesh, 300, 4), atol=1e-12)


def test_random_surface_area_weighted() -> None:
    # two triangles of areas 1/2 and 3/2 in separate planes
    mesh = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [3, 0, 5], [0, 1, 5]]),
                np.array([[0, 1, 2], [3, 4, 5]]))
    points = random_surface(mesh, 40_000, seed=0)
    assert abs((points[:, 2] == 0).mean() - 0.25) < 0.01
    low = points[points[:, 2] == 0]
    assert (low[:, 0] >= 0).all() and (low[:, 1] >= 0).all() and (low[:, 0] + low[:, 1] <= 1 + 1e-12).all()
    assert abs((low[:, 0] + low[:, 1] < np.sqrt(0.5)).mean() - 0.5) < 0.02  # uniform inside the triangle


def test_sample_input_methods() -> None:
    mesh = procedural_part("box_fillet", 0)
    assert np.array_equal(sample_input(mesh, 256, method="random", seed=3), random_surface(mesh, 256, seed=3))
    assert np.array_equal(sample_input(mesh, 256, method="poisson", seed=3), poisson_disk(mesh, 256, seed=3))
    with pytest.raises(ValueError, match="method"):
        sample_input(mesh, 10, method="grid", seed=0)


# --- corruption ----------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["diagonal", "absolute"])
def test_add_noise_sigma(mode: str) -> None:
    points = np.random.default_rng(0).uniform(-1, 1, (10_000, 3)) * [1, 2, 0.5]
    noisy, sigma_abs = add_noise(points, 0.02, mode=mode, seed=1)
    expected = 0.02 * np.linalg.norm([2, 4, 1]) if mode == "diagonal" else 0.02
    assert sigma_abs == pytest.approx(expected, rel=1e-3)
    assert np.allclose((noisy - points).std(axis=0), sigma_abs, rtol=0.03)
    assert np.array_equal(noisy, add_noise(points, 0.02, mode=mode, seed=1).noisy)
    assert np.array_equal(add_noise(points, 0.0, seed=1).noisy, points)


def test_add_outliers_exact_and_labelled() -> None:
    points = np.random.default_rng(0).normal(size=(1000, 3))
    result = add_outliers(points, 0.05, seed=2)
    assert result.is_outlier.sum() == 50 and result.is_far_outlier is None
    assert np.array_equal(result.points[~result.is_outlier], points[~result.is_outlier])
    assert not np.any(np.all(result.points[result.is_outlier] == points[result.is_outlier], axis=1))
    low, high = points.min(axis=0), points.max(axis=0)
    margin = (high - low) * 0.05
    assert (result.points >= low - margin).all() and (result.points <= high + margin).all()
    assert np.array_equal(result.points, add_outliers(points, 0.05, seed=2).points)
    assert add_outliers(points, 0.0, seed=2).is_outlier.sum() == 0


def test_far_outlier_labels() -> None:
    points = np.random.default_rng(1).uniform(-1, 1, (500, 3))
    points[:, 2] *= 0.01  # a noisy plane z = 0
    plane = lambda p: np.abs(p[:, 2])  # noqa: E731
    result = add_outliers(points, 0.2, seed=3, surface_distance=plane, sigma_abs=0.05)
    assert result.is_far_outlier is not None
    expected = result.is_outlier & (np.abs(result.points[:, 2]) > 0.2)
    assert np.array_equal(result.is_far_outlier, expected)
    square = Mesh(np.array([[-2.0, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    by_mesh = far_outliers(result.points, result.is_outlier, square, sigma_abs=0.05)
    assert np.array_equal(by_mesh, expected)


def test_make_case_protocol() -> None:
    mesh = procedural_part("revolve", 4)
    shifted = Mesh(mesh.vertices * 7 + [100, -50, 3], mesh.faces)
    case = make_case(shifted, n_input=512, sigma=0.01, outlier_fraction=0.1, seed=9, n_gt=1024)
    again = make_case(shifted, n_input=512, sigma=0.01, outlier_fraction=0.1, seed=9, n_gt=1024)
    assert all(np.array_equal(a, b) for a, b in zip(case[:-1], again[:-1]))
    assert np.array_equal(case.mesh.vertices, again.mesh.vertices)
    assert case.gt_points.shape == (1024, 3) and case.input_points.shape == (512, 3)
    assert np.isclose(np.linalg.norm(case.mesh.vertices, axis=1).max(), 1.0)
    assert p2f_distances(case.gt_points, case.mesh).max() < 1e-9
    assert case.is_outlier.sum() == 51 and not (case.is_far_outlier & ~case.is_outlier).any()
    assert 0 < case.is_far_outlier.sum() <= 51
    clean = make_case(shifted, n_input=512, sigma=0.0, seed=9, n_gt=1024)
    assert np.array_equal(clean.gt_points, case.gt_points)
    assert clean.sigma_abs == 0 and not clean.is_outlier.any()


def test_write_benchmark_set(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    save_mesh(meshes / "part.ply", procedural_part("extrude", 2))
    (meshes / "notes.txt").write_text("ignored\n")
    levels = (Level("clean", 0.0), Level("noisy", 0.01, "diagonal", 0.05))
    folders = write_benchmark_set(tmp_path / "out", meshes, seeds=(0, 1), levels=levels, n_input=128, n_gt=256)
    assert len(folders) == 4
    case = make_case(load_mesh(meshes / "part.ply"), n_input=128, sigma=0.01, outlier_fraction=0.05, seed=1, n_gt=256)
    folder = tmp_path / "out" / "part" / "noisy" / "seed1"
    assert folder in folders
    assert np.array_equal(np.load(folder / "input.npy"), case.input_points)
    assert np.array_equal(np.load(folder / "gt.npy"), case.gt_points)
    assert np.array_equal(np.load(folder / "is_far_outlier.npy"), case.is_far_outlier)
    meta = json.loads((folder / "case.json").read_text())
    assert meta["sigma_abs"] == case.sigma_abs and meta["outlier_fraction"] == 0.05
    assert np.allclose(load_mesh(tmp_path / "out" / "part" / "mesh.ply").vertices, case.mesh.vertices)
    assert [level.name for level in BENCHMARK_LEVELS][0] == "clean"


# --- bad inputs ----------------------------------------------------------------------------

@pytest.mark.parametrize("call, name", [
    (lambda: normalize_mesh(Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]))), "mesh"),
    (lambda: normalize_mesh(Mesh(np.eye(3), np.array([[0, 1, 5]]))), "mesh.faces"),
    (lambda: normalize_mesh("mesh.off"), "mesh"),  # type: ignore[arg-type]
    (lambda: poisson_disk(TETRA, 0, seed=0), "n"),
    (lambda: random_surface(TETRA, -1, seed=0), "n"),
    (lambda: random_surface(Mesh(np.eye(3)[:, :2], TETRA.faces[:1]), 3, seed=0), "mesh.vertices"),
    (lambda: add_noise(np.zeros((4, 2)), 0.1, seed=0), "points"),
    (lambda: add_noise(np.zeros((4, 3)), -0.1, seed=0), "sigma"),
    (lambda: add_noise(np.zeros((4, 3)), 0.1, mode="radius", seed=0), "mode"),
    (lambda: add_outliers(np.zeros((4, 3)), 1.5, seed=0), "fraction"),
    (lambda: add_outliers(np.zeros((4, 3)), 0.5, seed=0, sigma_abs=-1.0), "sigma_abs"),
    (lambda: procedural_parts(-1, seed=0), "count"),
])
def test_bad_inputs(call, name: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=f"^{name}"):
        call()
