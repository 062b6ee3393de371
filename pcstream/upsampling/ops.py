"""Neighbour searches and grouping for PU-Net in pure PyTorch (no CUDA extensions).

Shapes: B batch, N points, M centres, K neighbours, C channels; coordinates are
``(B, N, 3)`` float32 tensors in unit-sphere patch units. The searches (FPS, ball query,
k-NN) run under ``torch.no_grad()`` and return int64 indices: as in the CUDA ops of the
original code no gradient flows through them, only through the gathered values.
"""
from __future__ import annotations

import torch

__all__ = ["farthest_point_sample", "ball_members", "knn", "gather_points", "group", "three_nn_interpolate"]


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """xyz: (B, N, 3) → (B, M) int64 indices of M farthest points, starting from index 0.

    The (B, N, N) squared distances are computed once, with the same arithmetic as a
    per-pick difference, so each of the M − 1 sequential picks is a row lookup, a minimum
    and an argmax over the batch (a third of the small ops per pick of the direct form).
    """
    b, n, _ = xyz.shape
    dist = (xyz[..., 0, None] - xyz[:, None, :, 0]) ** 2
    for d in (1, 2):  # summed per coordinate, in order: (B, N, N) temporaries only
        dist += (xyz[..., d, None] - xyz[:, None, :, d]) ** 2
    dist = dist.reshape(b * n, n)
    base = torch.arange(b, device=xyz.device) * n
    nearest = dist[base].clone()
    picks = [torch.zeros(b, dtype=torch.int64, device=xyz.device)]
    for _ in range(1, m):
        picks.append(nearest.argmax(1))
        torch.minimum(nearest, dist.index_select(0, base + picks[-1]), out=nearest)
    return torch.stack(picks, 1)[:, :m]


@torch.no_grad()
def ball_members(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """xyz: (B, N, 3), centres: (B, M, 3) → (rows, balls), each (P,) int64 with one entry
    per ball member: ``rows`` indexes the flattened (B·N) points, ``balls`` the flattened
    (B·M) centres; sorted by ball, then by point index.

    PointNet++'s ball query without its padding: a ball's members are the first K points
    (in index order) within ``radius`` of its centre (PointNet++ fills a ball of fewer
    than K by repeating its first member, which cannot change a max-pool). Every centre
    must be one of the points (it is, after FPS), so each ball has a member.
    """
    n, m = xyz.shape[1], centres.shape[1]
    inside = torch.cdist(centres, xyz) <= radius
    inside &= torch.cumsum(inside, dim=-1, dtype=torch.int32) <= k
    batch, ball, point = inside.nonzero(as_tuple=True)
    return batch * n + point, batch * m + ball


@torch.no_grad()
def knn(query: torch.Tensor, xyz: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """query: (B, M, 3), xyz: (B, N, 3) → (distances (B, M, K), indices (B, M, K) int64).

    Ascending Euclidean distances; a query that is one of the points finds itself first.
    """
    d, idx = torch.cdist(query, xyz).topk(k, dim=-1, largest=False, sorted=True)
    return d, idx


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values: (B, N, C), idx: (B, M) → (B, M, C).

    One ``index_select`` of whole rows of the flattened (B·N, C) values: the same copy as
    ``torch.gather`` with an expanded index, without reading an index per element.
    """
    b, n, c = values.shape
    flat = (idx + torch.arange(b, device=idx.device).unsqueeze(1) * n).reshape(-1)
    return values.reshape(b * n, c).index_select(0, flat).reshape(b, idx.shape[1], c)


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
