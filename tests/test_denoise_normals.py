"""kNN and PCA normals of TPDn, each against a plain-loop twin."""
from __future__ import annotations

import numpy as np
import pytest

from pcstream.denoising.normals import (NORMAL_K, Neighbours, estimate_normals, knn, normal_terms, normals_from_offsets,
                                      offsets, spatial_order, tangent_basis)


def knn_naive(xyz: np.ndarray, k: int) -> Neighbours:
    """Brute force: all pairwise distances, self dropped by index."""
    n = len(xyz)
    dist = np.full((n, k), np.inf)
    idx = np.full((n, k), -1, dtype=np.int64)
    for i in range(n):
        d = np.linalg.norm(xyz - xyz[i], axis=1)
        others = [j for j in np.argsort(d, kind="stable") if j != i][:k]
        dist[i, :len(others)] = d[others]
        idx[i, :len(others)] = others
    return Neighbours(dist, idx)


def normals_naive(xyz: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    nb = knn_naive(xyz, k)
    normals, curvature = np.zeros_like(xyz), np.zeros(len(xyz))
    for i in range(len(xyz)):
        members = np.vstack([xyz[i], xyz[nb.idx[i][nb.idx[i] >= 0]]])
        centred = members - members.mean(axis=0)
        w, v = np.linalg.eigh(centred.T @ centred / len(members))
        normals[i], curvature[i] = v[:, 0], w[0] / w.sum()
    return normals, curvature


def test_knn_matches_brute_force():
    xyz = np.random.default_rng(0).random((300, 3))
    fast, slow = knn(xyz, k=8), knn_naive(xyz, 8)
    np.testing.assert_allclose(fast.dist, slow.dist, rtol=1e-12)
    assert np.array_equal(fast.idx, slow.idx)


def test_knn_pads_when_fewer_points_than_k():
    nb = knn(np.eye(3), k=5)
    assert nb.idx.shape == (3, 5)
    assert (nb.idx[:, 2:] == -1).all() and np.isinf(nb.dist[:, 2:]).all()
    assert (nb.idx[:, :2] != np.arange(3)[:, None]).all()


def test_knn_removes_self_among_duplicates():
    xyz = np.vstack([np.zeros((5, 3)), np.ones((1, 3))])
    nb = knn(xyz, k=3)
    assert not (nb.idx == np.arange(6)[:, None]).any()
    assert (nb.dist[:5] == 0).all()


def test_normals_match_plain_loop_up_to_sign():
    rng = np.random.default_rng(1)
    uv = rng.random((400, 2))
    xyz = np.column_stack([uv, 0.3 * np.sin(3 * uv[:, 0]) + 0.01 * rng.normal(size=400)])
    fast = estimate_normals(xyz)
    normals, curvature = normals_naive(xyz, NORMAL_K)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", fast.normals, normals)), 1.0, atol=1e-9)
    np.testing.assert_allclose(fast.curvature, curvature, atol=1e-12)


def test_plane_normal_is_exact_and_curvature_zero():
    rng = np.random.default_rng(2)
    xyz = np.column_stack([rng.random((200, 2)), np.full(200, 7.0)])
    res = estimate_normals(xyz)
    np.testing.assert_allclose(np.abs(res.normals[:, 2]), 1.0, atol=1e-12)
    assert np.abs(res.curvature).max() < 1e-12


def test_isotropic_cloud_has_high_curvature():
    res = estimate_normals(np.random.default_rng(3).normal(size=(500, 3)))
    assert np.median(res.curvature) > 0.15  # 1/3 for a perfectly isotropic neighbourhood


def test_identical_points_give_zero_curvature():
    res = estimate_normals(np.ones((20, 3)))
    assert (res.curvature == 0).all()
    np.testing.assert_allclose(np.linalg.norm(res.normals, axis=1), 1.0)


def test_tangent_basis_is_orthonormal():
    n = np.random.default_rng(4).normal(size=(100, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    u, v = tangent_basis(n)
    frame = np.stack([u, v, n], axis=1)
    np.testing.assert_allclose(frame @ frame.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (100, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(u, v), n), 1.0, atol=1e-12)


@pytest.mark.parametrize("bad", [np.zeros((4, 2)), np.zeros(3), [[1, 2, "x"]]])
def test_bad_points_raise(bad):
    with pytest.raises(ValueError):
        knn(bad, k=2)
    with pytest.raises(ValueError):
        estimate_normals(bad)


def test_bad_k_raises():
    with pytest.raises(ValueError, match="k"):
        knn(np.zeros((4, 3)), k=0)


def morton_naive(xyz: np.ndarray) -> list[int]:
    """Z-order by interleaving the 21 bits of each quantised coordinate in a loop."""
    low, extent = xyz.min(axis=0), float((xyz.max(axis=0) - xyz.min(axis=0)).max())
    codes = []
    for p in xyz:
        cell = [min(int((p[a] - low[a]) * ((2**21 - 1) / extent)), 2**21 - 1) for a in range(3)]
        codes.append(sum(((cell[a] >> b) & 1) << (3 * b + a) for b in range(21) for a in range(3)))
    return codes


def test_spatial_order_is_a_morton_sort_with_equal_rows_adjacent():
    rng = np.random.default_rng(5)
    xyz = np.vstack([rng.random((300, 3)) * [10, 3, 1], np.repeat(rng.random((20, 3)), 3, axis=0)])
    xyz = xyz[rng.permutation(len(xyz))]
    order = spatial_order(xyz)
    assert sorted(order.tolist()) == list(range(len(xyz)))
    codes = np.array(morton_naive(xyz), dtype=object)[order]
    assert all(a <= b for a, b in zip(codes[:-1], codes[1:]))
    rows = [tuple(r) for r in xyz[order]]
    seen, last = set(), None
    for r in rows:  # a row equal to an earlier one only ever follows it directly
        assert r not in seen or r == last
        seen.add(r)
        last = r
    assert len(spatial_order(np.zeros((0, 3)))) == 0 and spatial_order(np.ones((4, 3))).tolist() == [0, 1, 2, 3]


def test_closed_form_normals_match_eigh_and_fall_back_when_ill_conditioned():
    rng = np.random.default_rng(6)
    rel = rng.normal(size=(3000, 16, 3)) * rng.random((3000, 1, 3)) ** 2
    rel[:100] = rng.normal(size=(100, 16, 3))  # near-isotropic: eigenvalues close, LAPACK decides
    rel[100:110] = 0.0  # no spread at all
    res = normals_from_offsets(rel, np.ones((3000, 16), dtype=bool))
    pts = np.concatenate([np.zeros((3000, 1, 3)), rel], axis=1)
    centred = pts - pts.mean(axis=1, keepdims=True)
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / 17)
    np.testing.assert_allclose(np.linalg.norm(res.normals, axis=1), 1.0, atol=1e-12)
    total = w.sum(axis=1)
    expected = np.divide(np.maximum(w[:, 0], 0), total, out=np.zeros(3000), where=total > 0)
    np.testing.assert_allclose(res.curvature, expected, atol=1e-12)
    gap = (w[:, 1] - w[:, 0]) / np.maximum(w[:, 2], 1e-300)
    clear = gap > 1e-2
    assert clear.sum() > 2500
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", res.normals, v[:, :, 0]))[clear], 1.0, atol=1e-10)


def test_normal_terms_match_a_loop_and_are_zero_on_padding():
    rng = np.random.default_rng(9)
    xyz = rng.random((12, 3))
    nb = knn(xyz, k=14)  # 11 real neighbours, 3 padding columns
    normals = estimate_normals(xyz, neighbours=nb).normals
    terms = normal_terms(offsets(xyz, nb), normals, nb)
    for i in range(len(xyz)):
        for c, j in enumerate(nb.idx[i]):
            facing = abs(normals[i] @ normals[j]) if j >= 0 else 0.0
            along = abs((xyz[j] - xyz[i]) @ normals[j]) if j >= 0 else 0.0
            assert terms.facing[i, c] == pytest.approx(facing, abs=1e-15)
            assert terms.along[i, c] == pytest.approx(along, abs=1e-15)
    assert (nb.idx[:, -3:] == -1).all() and (terms.facing[:, -3:] == 0).all() and (terms.along[:, -3:] == 0).all()


def test_threaded_blocks_give_the_same_normals(monkeypatch):
    import pcstream.denoising.normals as module

    rel = np.random.default_rng(10).normal(size=(1000, 16, 3)) * [1.0, 1.0, 0.05]
    valid = np.ones((1000, 16), dtype=bool)
    one = normals_from_offsets(rel, valid)
    monkeypatch.setattr(module, "_BLOCK", 64)  # 16 blocks on two threads
    two = normals_from_offsets(rel, valid, threads=2)
    assert np.array_equal(one.normals, two.normals) and np.array_equal(one.curvature, two.curvature)
