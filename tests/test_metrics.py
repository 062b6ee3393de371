"""pcstream.metrics: hand-computed cases, naive twins, invariants, float32-safe P2F."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pcstream.meshio import Mesh
from pcstream.metrics import (cd, cd_l1, emd, fps, hd, inlier_retention, nn_distances, nnd_cv, outlier_recall,
                              p2f, p2f_distances, p2f_mean, p2f_p95, vnnd)
from pcstream.parts import procedural_part

CLOUD = st.integers(1, 25).flatmap(
    lambda n: arrays(np.float64, (n, 3), elements=st.floats(-10, 10, allow_subnormal=False)))
SETTINGS = settings(max_examples=40, deadline=None)
TRIANGLE = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))


# --- hand-computed cases -------------------------------------------------------------------

def test_chamfer_hausdorff_by_hand() -> None:
    pred = np.array([[0.0, 0, 0], [1, 0, 0]])
    gt = np.array([[0.0, 0, 0], [0, 2, 0]])
    # forward distances 0, 1; backward 0, 2
    assert cd(pred, gt) == pytest.approx(0.5 + 2.0)
    assert cd_l1(pred, gt) == pytest.approx(0.5 + 1.0)
    assert hd(pred, gt) == pytest.approx(2.0)


def test_emd_by_hand() -> None:
    pred = np.array([[0.0, 0, 0], [2, 0, 0]])
    gt = np.array([[3.0, 0, 0], [1, 0, 0]])
    assert emd(pred, gt) == (pytest.approx(1.0), False, 2)
    assert emd(pred, gt[::-1]).value == pytest.approx(1.0)
    assert emd(pred, pred[::-1]).value == 0.0


def test_emd_subsamples() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(30, 3))
    result = emd(a, b)
    assert result.subsampled and result.n == 30
    assert emd(a, b) == result
    capped = emd(a, a, max_points=10)
    assert capped.subsampled and capped.n == 10
    assert emd(a, a, max_points=10, seed=3) == emd(a, a, max_points=10, seed=3) != capped


def _emd_naive(a: np.ndarray, b: np.ndarray) -> float:
    return min(float(np.mean([np.linalg.norm(a[i] - b[j]) for i, j in enumerate(perm)]))
               for perm in itertools.permutations(range(len(b))))


def test_emd_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    for n in range(1, 7):
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        assert emd(a, b).value == pytest.approx(_emd_naive(a, b), rel=1e-12)


def test_p2f_by_hand() -> None:
    points = np.array([[0.2, 0.2, 0.5], [2, 0, 0], [-1, -1, 0], [0.5, 0.5, 0]])
    expected = np.array([0.5, 1.0, math.sqrt(2), 0.0])
    result = p2f(points, TRIANGLE)
    assert np.allclose(result.distances, expected, atol=1e-6)
    assert result.mean == pytest.approx(expected.mean(), abs=1e-6)
    assert result.p95 == pytest.approx(np.percentile(expected, 95), abs=1e-6)
    assert p2f_mean(points, TRIANGLE) == result.mean and p2f_p95(points, TRIANGLE) == result.p95


def test_spacing_by_hand() -> None:
    points = np.array([[0.0, 0, 0], [1, 0, 0], [3, 0, 0]])  # NN distances 1, 1, 2
    assert vnnd(points) == pytest.approx(2 / 9)
    assert nnd_cv(points) == pytest.approx(math.sqrt(2) / 4)
    assert math.isnan(nnd_cv(np.zeros((4, 3))))


def test_outlier_scores_by_hand() -> None:
    is_outlier = np.array([True, True, False, False, False, True])
    removed = np.array([True, False, True, False, False, True])
    assert outlier_recall(removed, is_outlier) == pytest.approx(2 / 3)
    assert inlier_retention(removed, is_outlier) == pytest.approx(2 / 3)
    none = np.zeros(6, dtype=bool)
    assert math.isnan(outlier_recall(removed, none)) and inlier_retention(removed, none) == 0.5
    assert math.isnan(inlier_retention(removed, ~none))


# --- naive twins ---------------------------------------------------------------------------

def _point_triangle_naive(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Distance to the plane if the foot is inside the triangle, else to the nearest edge."""
    best = math.inf
    for v0, v1 in ((a, b), (b, c), (c, a)):
        span = float(np.dot(v1 - v0, v1 - v0))
        t = np.clip(np.dot(p - v0, v1 - v0) / span, 0, 1) if span > 0 else 0.0
        best = min(best, float(np.linalg.norm(p - (v0 + t * (v1 - v0)))))
    n = np.cross(b - a, c - a)
    if np.linalg.norm(n) <= 1e-10 * max(float(np.dot(e, e)) for e in (b - a, c - b, a - c)):
        return best  # (nearly) collinear corners: only the edges are well defined
    n = n / np.linalg.norm(n)
    foot = p - np.dot(p - a, n) * n
    if all(np.dot(np.cross(v1 - v0, foot - v0), n) >= 0 for v0, v1 in ((a, b), (b, c), (c, a))):
        return float(abs(np.dot(p - a, n)))
    return best


def test_p2f_matches_naive_twin() -> None:
    mesh = procedural_part("box_fillet", 1)  # 336 faces, filleted or chamfered edges
    points = np.random.default_rng(2).uniform(-1.3, 1.3, (15, 3))
    naive = [min(_point_triangle_naive(p, *mesh.vertices[f]) for f in mesh.faces) for p in points]
    assert np.allclose(p2f_distances(points, mesh), naive, rtol=1e-12, atol=1e-14)


def test_p2f_triangle_soup_matches_naive_twin() -> None:
    """Slivers, needles, degenerate and huge triangles mixed, against the plain loop."""
    rng = np.random.default_rng(6)
    base = rng.uniform(-1, 1, (40, 3))
    long_axis = rng.normal(size=(40, 3)) * rng.choice([0.01, 0.3, 3.0], (40, 1))
    thin = rng.normal(size=(40, 3)) * rng.choice([0.0, 1e-4, 0.01, 0.3], (40, 1))
    vertices = np.concatenate([base, base + long_axis, base + long_axis / 2 + thin])
    mesh = Mesh(vertices, np.arange(120).reshape(3, 40).T.copy())
    points = np.concatenate([rng.uniform(-2, 2, (60, 3)), vertices[mesh.faces[:20]].mean(axis=1)])
    naive = [min(_point_triangle_naive(p, *vertices[f]) for f in mesh.faces) for p in points]
    assert np.allclose(p2f_distances(points, mesh), naive, rtol=1e-9, atol=1e-12)


def test_p2f_exact_on_a_sliver() -> None:
    """Open3D's float32 scene puts a point lying on this triangle 2e-3 away; ours is exact."""
    sliver = Mesh(np.array([[-0.2196, 0.4120, 0.6477], [-0.2203, 0.4169, 0.6443], [0.3932, -0.3611, -0.6041]]),
                  np.array([[0, 1, 2]]))
    weights = np.random.default_rng(7).dirichlet([1, 1, 1], 500)
    on_it = weights @ sliver.vertices
    assert p2f_distances(on_it, sliver).max() < 1e-12
    normal = np.cross(sliver.vertices[1] - sliver.vertices[0], sliver.vertices[2] - sliver.vertices[0])
    above = on_it + 0.003 * normal / np.linalg.norm(normal)
    assert np.allclose(p2f_distances(above, sliver), 0.003, rtol=1e-9)


def test_p2f_translation_invariant() -> None:
    mesh = procedural_part("revolve", 1)
    points = np.random.default_rng(3).uniform(-1.1, 1.1, (2000, 3))
    shift = np.array([5e5, 5e6, 0.0])
    base = p2f_distances(points, mesh)
    moved = p2f_distances(points + shift, Mesh(mesh.vertices + shift, mesh.faces))
    assert np.all(np.abs(moved - base) <= 1e-6 * np.maximum(base, 1.0))


def test_nn_distances_match_brute_force() -> None:
    rng = np.random.default_rng(4)
    q, r = rng.normal(size=(200, 3)), rng.normal(size=(150, 3))
    brute = np.array([min(np.linalg.norm(p - s) for s in r) for p in q])
    assert np.allclose(nn_distances(q, r), brute, rtol=1e-12)


def _fps_naive(points: np.ndarray, m: int, first: int) -> list[int]:
    chosen = [first]
    while len(chosen) < m:
        gaps = [min(float(np.sum((p - points[c]) ** 2)) for c in chosen) for p in points]
        chosen.append(int(np.argmax(gaps)))
    return chosen


def test_fps_matches_naive_twin() -> None:
    rng = np.random.default_rng(5)
    for n, m in ((1, 1), (30, 10), (120, 30)):
        points = rng.normal(size=(n, 3))
        fast = fps(points, m, seed=n)
        assert fast.dtype == np.int64 and fast.shape == (m,)
        assert fast.tolist() == _fps_naive(points, m, int(fast[0]))
        assert fast[0] == np.random.default_rng(n).integers(n)


def test_fps_spreads_points() -> None:
    line = np.column_stack([np.arange(101.0), np.zeros(101), np.zeros(101)])
    for seed in range(5):
        first, second, third = fps(line, 3, seed=seed).tolist()
        assert second == (0 if first >= 50 else 100)
        x = np.arange(101)
        assert third == np.argmax(np.minimum(np.abs(x - first), np.abs(x - second)))
    assert len(fps(line, 0)) == 0 and sorted(fps(line, 101).tolist()) == list(range(101))


# --- invariants ----------------------------------------------------------------------------

@SETTINGS
@given(CLOUD, CLOUD)
def test_distances_symmetric(a: np.ndarray, b: np.ndarray) -> None:
    assert cd(a, b) == pytest.approx(cd(b, a), rel=1e-12, abs=1e-12)
    assert cd_l1(a, b) == pytest.approx(cd_l1(b, a), rel=1e-12, abs=1e-12)
    assert hd(a, b) == hd(b, a)
    if len(a) == len(b):
        assert emd(a, b).value == pytest.approx(emd(b, a).value, rel=1e-9, abs=1e-12)


@SETTINGS
@given(CLOUD, st.randoms(use_true_random=False))
def test_zero_for_identical_and_permutation_invariant(a: np.ndarray, random) -> None:  # type: ignore[no-untyped-def]
    order = list(range(len(a)))
    random.shuffle(order)
    b = a[order]
    assert cd(a, b) == 0 and cd_l1(a, b) == 0 and hd(a, b) == 0 and emd(a, b).value == 0
    other = a[::-1] + 1.0
    assert cd(a, other) == pytest.approx(cd(b, other), rel=1e-12)
    assert hd(a, other) == hd(b, other)
    assert emd(a, other).value == pytest.approx(emd(b, other).value, rel=1e-9)
    if len(a) >= 2:
        assert vnnd(a) == pytest.approx(vnnd(b), rel=1e-12, abs=1e-300)


@SETTINGS
@given(CLOUD, CLOUD)
def test_hausdorff_bounds_chamfer(a: np.ndarray, b: np.ndarray) -> None:
    """cd_l1 <= 2 hd and cd <= 2 hd^2: each mean is at most its max."""
    h = hd(a, b)
    assert cd_l1(a, b) <= 2 * h * (1 + 1e-12) and cd(a, b) <= 2 * h * h * (1 + 1e-12)


# --- bad inputs ----------------------------------------------------------------------------

GOOD = np.zeros((4, 3))
FLAT = np.zeros((4, 2))


@pytest.mark.parametrize("call, name", [
    (lambda: cd(FLAT, GOOD), "pred"),
    (lambda: cd_l1(GOOD, FLAT), "gt"),
    (lambda: hd(np.empty((0, 3)), GOOD), "pred"),
    (lambda: emd(GOOD, GOOD, max_points=0), "max_points"),
    (lambda: emd(GOOD, [[1, 2]]), "gt"),
    (lambda: p2f(FLAT, TRIANGLE), "pred"),
    (lambda: p2f(GOOD, (np.eye(3), np.array([[0, 1, 3]]))), "mesh.faces"),
    (lambda: p2f(GOOD, np.eye(3)), "mesh"),
    (lambda: vnnd(GOOD[:1]), "points"),
    (lambda: nnd_cv(FLAT), "points"),
    (lambda: outlier_recall(np.zeros(3), np.zeros(3, dtype=bool)), "removed"),
    (lambda: inlier_retention(np.zeros(3, dtype=bool), np.zeros(4, dtype=bool)), "removed"),
    (lambda: fps(GOOD, 5), "m"),
    (lambda: fps(FLAT, 1), "points"),
])
def test_bad_inputs(call, name: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=f"^{name}"):
        call()
