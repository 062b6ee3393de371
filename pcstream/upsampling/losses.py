"""PU-Net training losses on (B, M, 3) float32 tensors in unit-sphere patch units.

Every matching (nearest neighbours, the EMD assignment) is computed without gradient;
the gradient flows only through the matched pairs, as with the original CUDA ops.
"""
from __future__ import annotations

import atexit
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from pcstream.upsampling.ops import gather_points, knn

__all__ = ["chamfer", "emd", "repulsion", "emd_assignment", "REPULSION_RADIUS", "REPULSION_H", "REPULSION_K"]

REPULSION_RADIUS = 0.07
REPULSION_H = 0.03
REPULSION_K = 5  # nearest neighbours including the point itself

_POOLS: dict[int, ProcessPoolExecutor] = {}


def chamfer(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Squared Chamfer distance, both directions: pred (B, M, 3), gt (B, G, 3) → scalar.

    mean_i min_j |p_i − g_j|² + mean_j min_i |p_i − g_j|², averaged over the batch.
    """
    with torch.no_grad():
        d = torch.cdist(pred, gt)
        to_gt, to_pred = d.argmin(2), d.argmin(1)
    forward = (pred - gather_points(gt, to_gt)).square().sum(-1).mean()
    backward = (gt - gather_points(pred, to_pred)).square().sum(-1).mean()
    return forward + backward


def emd_assignment(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """pred, gt: (M, 3) → (M,) int64 ``perm`` with pred[i] matched to gt[perm[i]].

    Exact bijection minimising the summed Euclidean (L2, not squared) cost, as PU-Net's
    auction match does (it bids on Euclidean distances).
    """
    rows, cols = linear_sum_assignment(cdist(pred, gt))
    perm = np.empty(len(rows), dtype=np.int64)
    perm[rows] = cols
    return perm


def _pool(workers: int) -> ProcessPoolExecutor:
    if workers not in _POOLS:
        _POOLS[workers] = ProcessPoolExecutor(max_workers=workers)
    return _POOLS[workers]


@atexit.register
def _close_pools() -> None:
    for pool in _POOLS.values():
        pool.shutdown(cancel_futures=True)


def emd(pred: torch.Tensor, gt: torch.Tensor, *, workers: int = 1) -> torch.Tensor:
    """Earth mover's distance by exact assignment: pred, gt (B, M, 3) → scalar.

    The matching minimises the L2 cost (``emd_assignment``, in a process pool of
    ``workers`` processes when > 1); the loss is the mean over batch and points of the
    squared L2 distance of the matched pairs.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"emd: pred and gt must have equal shapes, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    p = pred.detach().double().cpu().numpy()
    g = gt.detach().double().cpu().numpy()
    if workers > 1:
        perms = list(_pool(workers).map(emd_assignment, p, g))
    else:
        perms = [emd_assignment(a, b) for a, b in zip(p, g)]
    idx = torch.from_numpy(np.stack(perms)).to(pred.device)
    return (pred - gather_points(gt, idx)).square().sum(-1).mean()


def repulsion(pred: torch.Tensor, *, radius: float = REPULSION_RADIUS, h: float = REPULSION_H,
              k: int = REPULSION_K) -> torch.Tensor:
    """PU-Net repulsion (the original ``get_repulsion_loss4``): pred (B, M, 3) → scalar.

    mean over points and their k − 1 nearest other points of radius − d·exp(−d²/h²),
    d the Euclidean distance. The original gathers the neighbours with a radius-0.07 ball
    query padded by duplicates; plain k-NN differs only for neighbours beyond 0.07, whose
    term is within 0.07·exp(−0.07²/h²) < 3e-4 of ``radius`` either way.
    """
    _, idx = knn(pred, pred, k)
    b, m, _ = pred.shape
    neighbours = gather_points(pred, idx[..., 1:].reshape(b, -1)).reshape(b, m, k - 1, 3)
    d2 = (neighbours - pred.unsqueeze(2)).square().sum(-1).clamp_min(1e-12)
    return (radius - d2.sqrt() * torch.exp(-d2 / h**2)).mean()
