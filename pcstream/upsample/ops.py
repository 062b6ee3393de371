"""Neighbour searches and grouping for PU-Net in pure PyTorch (no CUDA extensions).

Shapes: B batch, N points, M centres, K neighbours, C channels; coordinates are
``(B, N, 3)`` float32 tensors in unit-sphere patch units. The searches (FPS, ball query,
k-NN) run under ``torch.no_grad()`` and return int64 indices: as in the CUDA ops of the
original code no gradient flows through them, only through the gathered values.
"""
from __future__ import annotations

import torch

__all__ = ["farthest_point_sample", "ball_query", "knn", "gather_points", "group", "three_nn_interpolate"]


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """xyz: (B, N, 3) → (B, M) int64 indices of M farthest points, starting from index 0.

    Each iteration is vectorised over the batch; the loop runs over the M picks.
    """
    b, n, _ = xyz.shape
    idx = torch.zeros(b, m, dtype=torch.int64, device=xyz.device)
    nearest = torch.full((b, n), float("inf"), dtype=xyz.dtype, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    last = torch.zeros(b, dtype=torch.int64, device=xyz.device)
    for i in range(1, m):
        d = ((xyz - xyz[rows, last].unsqueeze(1)) ** 2).sum(-1)
        torch.minimum(nearest, d, out=nearest)
        last = nearest.argmax(1)
        idx[:, i] = last
    return idx


@torch.no_grad()
def ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """xyz: (B, N, 3), centres: (B, M, 3) → (B, M, K) int64 indices into xyz.

    PointNet++ semantics: the first K points (in index order) within ``radius`` of each
    centre, padded by repeating the first one. Every centre must be one of the points (it
    is, after FPS), so each ball holds at least one point.
    """
    n = xyz.shape[1]
    inside = torch.cdist(centres, xyz) <= radius
    order = torch.arange(n, device=xyz.device).expand_as(inside)
    keyed = torch.where(inside, order, n)
    first = keyed.topk(min(k, n), dim=-1, largest=False, sorted=True).values
    if k > n:
        first = torch.cat([first, first.new_full((*first.shape[:2], k - n), n)], dim=-1)
    return torch.where(first == n, first[..., :1], first)


@torch.no_grad()
def knn(query: torch.Tensor, xyz: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """query: (B, M, 3), xyz: (B, N, 3) → (distances (B, M, K), indices (B, M, K) int64).

    Ascending Euclidean distances; a query that is one of the points finds itself first.
    """
    d, idx = torch.cdist(query, xyz).topk(k, dim=-1, largest=False, sorted=True)
    return d, idx


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values: (B, N, C), idx: (B, M) → (B, M, C)."""
    return torch.gather(values, 1, idx.unsqueeze(-1).expand(-1, -1, values.shape[-1]))


def group(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values: (B, N, C), idx: (B, M, K) → (B, M, K, C)."""
    b, m, k = idx.shape
    return gather_points(values, idx.reshape(b, m * k)).reshape(b, m, k, values.shape[-1])


def three_nn_interpolate(xyz: torch.Tensor, known_xyz: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """Interpolate features known at ``known_xyz`` onto ``xyz`` from the 3 nearest.

    xyz: (B, N, 3), known_xyz: (B, M, 3), known: (B, M, C) → (B, N, C).
    Weights are inverse *squared* distances, normalised, as in the original TF
    ``three_nn`` op (which returns squared distances); the weights carry no gradient.
    """
    d, idx = knn(xyz, known_xyz, 3)
    with torch.no_grad():
        w = 1.0 / d.square().clamp_min(1e-10)
        w = w / w.sum(-1, keepdim=True)
    return (group(known, idx) * w.unsqueeze(-1)).sum(2)
