"""PU-Net model and its pure-torch neighbour ops, each against a plain-loop twin."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.upsampling.model import NSAMPLE, PUNet
from pcstream.upsampling.ops import ball_members, farthest_point_sample, group, knn, three_nn_interpolate
from pcstream.upsampling.registry import build_model, get_upsampler
from pcstream.errors import InputError


def fps_naive(xyz: np.ndarray, m: int) -> list[int]:
    picked = [0]
    for _ in range(1, m):
        d = [min(float(np.sum((p - xyz[j]) ** 2)) for j in picked) for p in xyz]
        picked.append(int(np.argmax(d)))
    return picked


def ball_query_naive(xyz: np.ndarray, centres: np.ndarray, radius: float, k: int, *,
                     pad: bool = True) -> list[list[int]]:
    """PointNet++'s ball query: the first k points within radius, padded with the first."""
    out = []
    for c in centres:
        inside = [j for j, p in enumerate(xyz) if np.linalg.norm(p - c) <= radius][:k]
        out.append(inside + [inside[0]] * (k - len(inside)) if pad else inside)
    return out


def interpolate_naive(xyz: np.ndarray, known_xyz: np.ndarray, known: np.ndarray) -> np.ndarray:
    out = np.zeros((len(xyz), known.shape[1]))
    for i, p in enumerate(xyz):
        d = np.linalg.norm(known_xyz - p, axis=1)
        nearest = np.argsort(d, kind="stable")[:3]
        w = 1.0 / np.maximum(d[nearest] ** 2, 1e-10)
        out[i] = (w[:, None] * known[nearest]).sum(0) / w.sum()
    return out


def cloud(seed: int, b: int, n: int) -> torch.Tensor:
    x = torch.from_numpy(np.random.default_rng(seed).uniform(-1, 1, (b, n, 3))).float()
    return x


def test_parameter_count_is_the_published_one():
    assert sum(p.numel() for p in PUNet(4).parameters()) == 814_307


def test_parameter_count_grows_by_one_branch_per_ratio():
    branch = (259 * 256 + 256) + (256 * 128 + 128)
    assert sum(p.numel() for p in PUNet(2).parameters()) == 814_307 - 2 * branch


@pytest.mark.parametrize("ratio,n", [(4, 64), (2, 32)])
def test_output_shape_is_ratio_times_n(ratio, n):
    out = PUNet(ratio)(cloud(0, 3, n))
    assert out.shape == (3, ratio * n, 3) and out.dtype == torch.float32


@pytest.mark.parametrize("bad", [torch.zeros(2, 30, 3), torch.zeros(2, 32, 2), torch.zeros(32, 3)])
def test_bad_input_shapes_are_refused(bad):
    with pytest.raises(ValueError, match="xyz"):
        PUNet(4)(bad)


def test_ratio_below_one_is_refused():
    with pytest.raises(ValueError, match="ratio"):
        PUNet(0)


def test_every_parameter_gets_a_gradient_and_searches_carry_none():
    torch.manual_seed(0)
    model = PUNet(4)
    x = cloud(1, 2, 64).requires_grad_(True)
    model(x).square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    idx = farthest_point_sample(x, 8)
    assert idx.dtype == torch.int64 and not idx.requires_grad


@pytest.mark.parametrize("level", [0, 2, 3])
def test_set_abstraction_equals_the_grouped_concat_form_in_values_and_gradients(level):
    """The factorised first layer and the max over each ball's distinct members only are
    the published grouped form (concat, full MLP on all K rows, max): same outputs, same
    gradients for the features and every weight, with both padded and full balls."""
    torch.manual_seed(level)
    sa = PUNet(4).sa[level]
    in_channels = sa.mlp[0].in_features - 3
    xyz = cloud(level, 2, 64)
    xyz[:, :40] *= 0.01  # a tight cluster (its balls hold more than K points) in a sparse cloud
    feats = torch.randn(2, 64, in_channels, requires_grad=True) if in_channels else None
    centres = xyz[:, 32:48]
    idx = torch.tensor([ball_query_naive(x.numpy(), c.numpy(), sa.radius, NSAMPLE) for x, c in zip(xyz, centres)])
    distinct = torch.tensor([[len(set(ball.tolist())) for ball in batch] for batch in idx])
    assert distinct.min() < NSAMPLE and distinct.max() == NSAMPLE

    def grouped() -> torch.Tensor:
        rel = group(xyz, idx) - centres.unsqueeze(2)
        return torch.relu(sa.mlp(torch.cat([rel, group(feats, idx)], -1) if in_channels else rel)).amax(2)

    def grads(out: torch.Tensor) -> list[torch.Tensor]:
        inputs = [*sa.parameters(), *([feats] if in_channels else [])]
        return list(torch.autograd.grad(out.square().sum(), inputs))

    fast, naive = sa(xyz, centres, feats), grouped()
    torch.testing.assert_close(fast, naive, rtol=1e-5, atol=1e-5)
    for a, b in zip(grads(fast), grads(naive)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(8, 40), m=st.integers(1, 8))
def test_fps_matches_naive(seed, n, m):
    xyz = cloud(seed, 2, n)
    fast = farthest_point_sample(xyz, m)
    for b in range(2):
        assert fast[b].tolist() == fps_naive(xyz[b].double().numpy(), m)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), radius=st.floats(0.05, 1.5), k=st.integers(1, 30))
def test_ball_members_are_the_ball_query_without_its_padding(seed, radius, k):
    xyz = cloud(seed, 2, 24)
    centres = xyz[:, ::3]
    rows, balls = ball_members(xyz, centres, radius, k)
    assert (balls[1:] >= balls[:-1]).all()  # grouped by ball
    for b in range(2):
        want = ball_query_naive(xyz[b].numpy(), centres[b].numpy(), radius, k, pad=False)
        assert [(rows[balls == b * 8 + m] - b * 24).tolist() for m in range(8)] == want


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_knn_and_interpolation_match_naive(seed):
    xyz, known_xyz = cloud(seed, 1, 20), cloud(seed + 1, 1, 9)
    known = torch.randn(1, 9, 4, generator=torch.Generator().manual_seed(seed))
    d, idx = knn(xyz, known_xyz, 3)
    brute = torch.cdist(xyz[0].double(), known_xyz[0].double())
    torch.testing.assert_close(d[0].double(), brute.sort(1).values[:, :3], rtol=1e-5, atol=1e-5)
    want = interpolate_naive(xyz[0].double().numpy(), known_xyz[0].double().numpy(), known[0].double().numpy())
    np.testing.assert_allclose(three_nn_interpolate(xyz, known_xyz, known)[0].numpy(), want, rtol=1e-4, atol=1e-5)


def test_registry_builds_punet_and_refuses_unknown_names():
    assert isinstance(build_model("punet"), PUNet)
    assert get_upsampler("punet").patch_size == 256
    with pytest.raises(InputError, match="unknown upsampler"):
        get_upsampler("nope")


def test_head_predicts_offsets_from_the_expanded_input_point():
    model = PUNet(3)
    with torch.no_grad():
        for p in model.head.parameters():
            p.zero_()
    x = cloud(2, 2, 64)
    out = model(x)
    for i in range(3):
        assert torch.equal(out[:, i * 64:(i + 1) * 64], x)
