"""Local GP3-style triangulation: a plain-loop twin built on scipy's 2-D Delaunay, edge
bookkeeping twins, locality (tiles reproduce fans) and the comparison with PCL's GP3."""
from __future__ import annotations

import importlib.util
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

from pcstream.denoising.normals import NORMAL_K, estimate_normals, knn, tangent_basis
from pcstream.denoising.edges import edge_groups, manifold, sort_rows, unique_rows
from pcstream.denoising.triangulate import count_edge_uses, edge_adjacency, local_fans, triangulate

ROOT = Path(__file__).resolve().parents[1]


def bumpy_surface(n: int, seed: int) -> np.ndarray:
    uv = np.random.default_rng(seed).random((n, 2))
    return np.column_stack([uv, 0.15 * np.sin(4 * uv[:, 0]) * np.cos(3 * uv[:, 1])])


def fans_naive(xyz, normals, *, mu=2.5, max_neighbours=16, min_angle=10.0, max_angle=120.0, surface=45.0):
    """Per point: candidates in a loop, the Delaunay triangulation of the centre and its
    projected candidates, the triangles at the centre (counter-clockwise), angle filter."""
    nb = knn(xyz, k=max_neighbours)
    u, v = tangent_basis(normals)
    out = set()
    for i in range(len(xyz)):
        limit = mu * nb.dist[i][nb.dist[i] > 0].min()
        cand = [j for j, d in zip(nb.idx[i], nb.dist[i])
                if j >= 0 and 0 < d <= limit and abs(normals[i] @ normals[j]) >= np.cos(np.radians(surface))]
        if len(cand) < 2:
            continue
        rel = xyz[cand] - xyz[i]
        plane = np.vstack([[0.0, 0.0], np.column_stack([rel @ u[i], rel @ v[i]])])
        try:
            tri = Delaunay(plane).simplices
        except Exception:  # collinear candidates: no triangle
            continue
        for s in tri:
            if 0 not in s:
                continue
            a, b = (int(x) for x in s if x != 0)
            pa, pb = plane[a], plane[b]
            if pa[0] * pb[1] - pa[1] * pb[0] < 0:
                a, b = b, a
            p = xyz[[i, cand[a - 1], cand[b - 1]]]
            angles = []
            for k in range(3):
                e1, e2 = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
                angles.append(np.degrees(np.arccos(np.clip(e1 @ e2 / np.linalg.norm(e1) / np.linalg.norm(e2), -1, 1))))
            if min(angles) >= min_angle and max(angles) <= max_angle:
                out.add((i, cand[a - 1], cand[b - 1]))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fans_match_delaunay_twin(seed):
    xyz = bumpy_surface(400, seed)
    normals = estimate_normals(xyz).normals
    fast = {tuple(int(x) for x in row) for row in local_fans(xyz, normals, max_neighbours=16)}
    slow = fans_naive(xyz, normals)
    assert len(slow) > 400
    # Cocircular ties may resolve differently; on random points they essentially never occur.
    assert len(fast ^ slow) <= 0.002 * len(slow)


def edge_uses_naive(triangles):
    uses = Counter()
    for t in triangles:
        a, b, c = sorted(int(x) for x in t)
        uses.update([(a, b), (a, c), (b, c)])
    return uses


def test_edge_bookkeeping_matches_loops():
    rng = np.random.default_rng(5)
    triangles = np.sort(rng.integers(0, 12, size=(60, 3)), axis=1)
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])]
    uses = edge_uses_naive(triangles)
    assert sorted(count_edge_uses(triangles).tolist()) == sorted(uses.values())
    pairs = set()
    for i in range(len(triangles)):
        for j in range(i + 1, len(triangles)):
            if len(set(triangles[i]) & set(triangles[j])) >= 2:
                pairs.add((i, j))
    assert {tuple(p) for p in edge_adjacency(triangles).tolist()} == pairs


def test_triangulation_is_manifold_and_consistent():
    xyz = bumpy_surface(2000, 7)
    normals = estimate_normals(xyz).normals
    umbrella = knn(xyz, k=6).dist.mean(axis=1)
    tri = triangulate(xyz, normals, spacing=umbrella)
    assert count_edge_uses(tri.triangles).max() <= 2
    assert (np.diff(tri.triangles, axis=1) > 0).all()
    assert len(np.unique(tri.triangles, axis=0)) == len(tri.triangles)
    assert ((tri.votes >= 2) & (tri.votes <= 3)).all()
    # With mu times the umbrella radius a random patch is covered (~2 triangles per point
    # without the angle limits); with PCL's mu * d1 it is not, as PCL's own GP3 is not.
    assert 1.5 * len(xyz) < len(tri.triangles) < 2.1 * len(xyz)
    assert len(np.unique(tri.triangles)) > 0.98 * len(xyz)
    assert len(triangulate(xyz, normals).triangles) < 0.6 * len(tri.triangles)


def test_votes_option_keeps_superset():
    xyz = bumpy_surface(800, 8)
    normals = estimate_normals(xyz).normals
    one = {tuple(t) for t in triangulate(xyz, normals, min_votes=1).triangles.tolist()}
    three = {tuple(t) for t in triangulate(xyz, normals, min_votes=3).triangles.tolist()}
    assert three < one


def test_fans_are_local_so_tiles_reproduce_them():
    xyz = bumpy_surface(3000, 9)
    normals = estimate_normals(xyz).normals
    full = local_fans(xyz, normals)
    centre = np.array([0.5, 0.5])
    inner = np.flatnonzero(np.linalg.norm(xyz[:, :2] - centre, axis=1) < 0.1)
    part = np.flatnonzero(np.linalg.norm(xyz[:, :2] - centre, axis=1) < 0.25)  # inner + a wide halo
    sub = local_fans(xyz[part], normals[part])
    mine = {tuple(part[r]) for r in sub.tolist() if part[r[0]] in set(inner.tolist())}
    theirs = {tuple(r) for r in full.tolist() if r[0] in set(inner.tolist())}
    assert mine == theirs and len(theirs) > 2 * len(inner)


def test_filters_remove_candidates():
    xyz = bumpy_surface(600, 10)
    normals = estimate_normals(xyz).normals
    base = len(local_fans(xyz, normals))
    assert len(local_fans(xyz, normals, max_angle=90.0)) < base
    assert len(local_fans(xyz, normals, radius=1e-3)) == 0
    tilted = normals.copy()
    tilted[::2] = np.cross(normals[::2], [0.0, 0.0, 1.0]) + 1e-9
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    assert len(local_fans(xyz, tilted)) < 0.7 * base  # surface-angle test drops half the pairs


def test_degenerate_inputs_give_empty_or_valid_results():
    line = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)])
    assert len(triangulate(line, estimate_normals(line).normals).triangles) == 0
    empty = triangulate(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.triangles.shape == (0, 3) and empty.adjacency.shape == (0, 2)


@pytest.mark.parametrize("kwargs", [{"mu": 0.0}, {"radius": -1.0}, {"max_neighbours": 1}, {"min_votes": 4}])
def test_bad_options_raise(kwargs):
    xyz = bumpy_surface(50, 11)
    with pytest.raises(ValueError):
        triangulate(xyz, estimate_normals(xyz).normals, **kwargs)


def test_bad_normals_shape_raises():
    with pytest.raises(ValueError, match="normals"):
        triangulate(np.zeros((5, 3)), np.zeros((4, 3)))


@pytest.mark.skipif(shutil.which("pcl_gp3_surface") is None, reason="PCL tools (pcl_gp3_surface) not installed")
def test_against_pcl_gp3_on_bun0(shared, tmp_path):
    shared("scans", "bun0.pcd")
    spec = importlib.util.spec_from_file_location("gp3_compare", ROOT / "benchmarks" / "gp3_compare.py")
    gp3 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gp3)
    res = gp3.compare("bun0", gp3.CLOUDS["bun0"], tmp_path)
    pcl, ours = res["pcl"], res["votes>=2"]
    assert abs(ours["triangles"] / pcl["triangles"] - 1) <= 0.15
    assert abs(ours["median_edge"] / pcl["median_edge"] - 1) <= 0.10
    assert ours["non_manifold_edges"] <= pcl["non_manifold_edges"]


def manifold_naive(triangles, votes, quality):
    """Passes until no edge has more than two live triangles: on each over-used edge all
    but the two best (most votes, then best quality) go, all edges at once."""
    keep = [True] * len(triangles)
    while True:
        users = {}
        for t, tri in enumerate(triangles):
            if keep[t]:
                a, b, c = sorted(int(x) for x in tri)
                for e in ((a, b), (a, c), (b, c)):
                    users.setdefault(e, []).append(t)
        drop = {t for ts in users.values() if len(ts) > 2
                for t in sorted(ts, key=lambda t: (-votes[t], -quality[t]))[2:]}
        if not drop:
            return np.array(keep)
        for t in drop:
            keep[t] = False


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_manifold_clean_up_matches_a_loop(seed):
    rng = np.random.default_rng(seed)
    triangles, _ = unique_rows(sort_rows(rng.integers(0, 15, size=(150, 3))), 15)
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])]
    votes, quality = rng.integers(1, 4, len(triangles)), rng.random(len(triangles))
    keys, owner, starts = edge_groups(triangles)
    keep = manifold(keys, owner, starts, votes, quality)
    assert np.array_equal(keep, manifold_naive(triangles, votes, quality))
    assert count_edge_uses(triangles[keep]).max() <= 2 < count_edge_uses(triangles).max()


def test_fans_do_not_depend_on_point_order():
    xyz = bumpy_surface(1500, 12)
    normals = estimate_normals(xyz).normals
    perm = np.random.default_rng(13).permutation(len(xyz))
    base = triangulate(xyz, normals)
    moved = triangulate(xyz[perm], normals[perm])
    back = {tuple(t) for t in np.sort(perm[moved.triangles], axis=1).tolist()}
    assert back == {tuple(t) for t in base.triangles.tolist()}


def test_threads_and_batches_do_not_change_the_triangulation(monkeypatch):
    import pcstream.denoising.triangulate as module

    xyz = bumpy_surface(3000, 12)
    nb = knn(xyz, k=NORMAL_K)
    normals = estimate_normals(xyz, neighbours=nb).normals
    base = triangulate(xyz, normals, neighbours=nb)
    monkeypatch.setattr(module, "_CHUNK", 256)  # 12 batches, run on two threads
    split = triangulate(xyz, normals, neighbours=nb, threads=2)
    for a, b in zip(base, split):
        assert np.array_equal(a, b)
