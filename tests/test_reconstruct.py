"""Poisson meshing (``pcstream mesh``): a surface where the points are, and clear refusals."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pcstream.cli import main
from pcstream.errors import InputError
from pcstream.meshio import load_mesh
from pcstream.reconstruct import poisson_mesh


def _sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1)[:, None]


def test_a_sphere_meshes_onto_itself() -> None:
    result = poisson_mesh(_sphere(5_000), depth=7)
    radius = np.linalg.norm(result.mesh.vertices, axis=1)
    assert np.abs(radius - 1).mean() < 0.01 and len(result.mesh.faces) > 1_000
    assert result.trimmed > 0 and len(result.density) == len(result.mesh.vertices)


def test_cli_meshes_a_real_scan(tmp_path: Path, shared) -> None:
    src = shared("scans", "bun0.pcd")
    out = tmp_path / "bun0.ply"
    assert main(["mesh", str(src), "-o", str(out), "--depth", "7", "-q"]) == 0
    mesh = load_mesh(out)
    from pcstream.io import read_coordinates

    points = read_coordinates(src, drop_nan=True)
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(points).query(mesh.vertices)
    spacing = np.median(cKDTree(points).query(points, k=2)[0][:, 1])
    assert len(mesh.faces) > 500 and np.median(gap) < 2 * spacing  # the surface lies on the scan


@pytest.mark.parametrize("points, message", [
    (_sphere(50), "too few to mesh"),
    (np.column_stack([np.random.default_rng(1).uniform(size=(500, 2)), np.zeros(500)]), "one plane"),
    (np.column_stack([np.linspace(0, 1, 500)] * 3), "one plane"),
])
def test_clouds_that_cannot_be_meshed_are_refused(tmp_path: Path, points: np.ndarray, message: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(InputError, match=message):
        poisson_mesh(points)
    src = tmp_path / "in.xyz"
    np.savetxt(src, points)
    out = tmp_path / "out.ply"
    assert main(["mesh", str(src), "-o", str(out), "-q"]) == 2
    assert message in capsys.readouterr().err and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.xyz"]


@pytest.mark.parametrize("args, message", [
    (["--depth", "20"], "--depth"), (["--trim", "1.5"], "--trim"), (["-o", "x.laz"], "mesh extension"),
])
def test_bad_options_are_refused(tmp_path: Path, args: list[str], message: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "in.xyz"
    np.savetxt(src, _sphere(500))
    argv = ["mesh", str(src), "-q"] + (args if "-o" in args else ["-o", str(tmp_path / "out.ply"), *args])
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.xyz"]
