"""PU-Net (Yu et al., CVPR 2018) as published, in pure PyTorch.

Input: (B, N, 3) float32 patches normalised to the unit sphere; output: (B, r·N, 3).
Layout follows the original TF code (yulequan/PU-Net ``model_generator2_2new6.py``):
four set-abstraction levels on N, N/2, N/4, N/8 points with ball radii 0.05/0.1/0.2/0.3
and 32 neighbours, feature propagation of levels 2–4 to 64 channels each, a 259-channel
concat with xyz and the level-1 features, r separate expansion branches 259→256→128
concatenated along the point axis (branch-major: output index = i·N + n), and a
coordinate head 128→64→3. ReLU after every layer but the last; no batch norm.

One departure: the head predicts an **offset** from the input point each output point
is expanded from (output i·N + n = xyz[n] + head(...)), not absolute coordinates; its last
layer starts at a tenth of the default init. Same parameters (814 307 for r = 4). An
untrained residual model starts at the input's own Chamfer distance (validation CD
0.0038, unit-sphere patch units) and passes below it within 50 CPU steps, where the
absolute-coordinate model was still at twice the input's CD after 1 100 steps.

The 1×1 convolutions are ``nn.Linear`` layers on channel-last tensors (same parameters,
one GEMM each). Level 1 takes all N points as centres: FPS of N out of N points is a
permutation, and the result does not depend on the centres' order.
"""
from __future__ import annotations

from typing import cast

import torch
from torch import nn

from pcstream.upsampling.ops import ball_members, farthest_point_sample, gather_points, three_nn_interpolate

__all__ = ["PUNet", "SA_RADII", "SA_WIDTHS", "NSAMPLE"]

SA_RADII = (0.05, 0.1, 0.2, 0.3)
SA_WIDTHS = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
NSAMPLE = 32
FP_WIDTH = 64
EXPANSION_WIDTHS = (256, 128)
HEAD_WIDTH = 64


def mlp(widths: tuple[int, ...], *, last_relu: bool = True) -> nn.Sequential:
    """A stack of linear layers ``widths[0] → … → widths[-1]`` with ReLU between."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(widths) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """Ball-query grouping, relative xyz concatenated to the features, MLP, max-pool.

    The first layer is linear, so it is applied to the N points before grouping and to
    the M centres once: W·[x_j − c, f_j] + b = (W_x·x_j + W_f·f_j) − (W_x·c − b). This is
    the same function with K·M/N times fewer first-layer products.

    PointNet++ pads a ball with fewer than K points by repeating its first member; a
    repeat gives the same MLP row and cannot change the max, so the rest of the MLP runs
    on each ball's members only (5–13 % of the K·M rows on 256-point surface patches: the
    radii are those of 1 024-point patches) and a segment max pools them.
    """

    def __init__(self, radius: float, in_channels: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.radius = radius
        self.mlp = mlp((in_channels + 3, *widths), last_relu=False)

    def forward(self, xyz: torch.Tensor, centres: torch.Tensor, features: torch.Tensor | None) -> torch.Tensor:
        """xyz (B, N, 3), centres (B, M, 3), features (B, N, C) or None → (B, M, C')."""
        b, n, _ = xyz.shape
        m = centres.shape[1]
        rows, balls = ball_members(xyz, centres, self.radius, NSAMPLE)
        first = cast(nn.Linear, self.mlp[0])
        w_xyz = first.weight[:, :3]
        points = xyz @ w_xyz.T
        if features is not None:
            points = points + features @ first.weight[:, 3:].T
        offset = centres @ w_xyz.T - first.bias
        hidden = self.mlp[1:](points.reshape(b * n, -1)[rows] - offset.reshape(b * m, -1)[balls])
        pooled = hidden.new_zeros(b * m, hidden.shape[1]).scatter_reduce(
            0, balls.unsqueeze(1).expand_as(hidden), hidden, "amax", include_self=False)
        # The MLP's last ReLU commutes with the max-pool (ReLU is monotone): applied after
        # it, out of place (the segment max's backward needs its output).
        return torch.relu(pooled).reshape(b, m, -1)


class PUNet(nn.Module):
    """PU-Net generator: (B, N, 3) → (B, ratio·N, 3); N must be divisible by 8."""

    def __init__(self, ratio: int = 4) -> None:
        super().__init__()
        if ratio < 1:
            raise ValueError(f"ratio: expected an integer ≥ 1, got {ratio}")
        self.ratio = ratio
        ins = (0, SA_WIDTHS[0][-1], SA_WIDTHS[1][-1], SA_WIDTHS[2][-1])
        self.sa = nn.ModuleList(SetAbstraction(r, c, w) for r, c, w in zip(SA_RADII, ins, SA_WIDTHS))
        self.fp = nn.ModuleList(mlp((w[-1], FP_WIDTH)) for w in SA_WIDTHS[1:])
        concat = 3 + SA_WIDTHS[0][-1] + FP_WIDTH * len(self.fp)
        self.expansion = nn.ModuleList(mlp((concat, *EXPANSION_WIDTHS)) for _ in range(ratio))
        self.head = mlp((EXPANSION_WIDTHS[-1], HEAD_WIDTH, 3), last_relu=False)
        last = cast(nn.Linear, self.head[-1])
        with torch.no_grad():
            last.weight.mul_(0.1)
            last.bias.zero_()

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        n = xyz.shape[1]
        if xyz.ndim != 3 or xyz.shape[2] != 3 or n % 8:
            raise ValueError(f"xyz: expected (B, N, 3) with N divisible by 8, got {tuple(xyz.shape)}")
        level_xyz = [xyz]
        features = [self.sa[0](xyz, xyz, None)]
        for sa in self.sa[1:]:
            prev = level_xyz[-1]
            centres = gather_points(prev, farthest_point_sample(prev, prev.shape[1] // 2))
            features.append(sa(prev, centres, features[-1]))
            level_xyz.append(centres)
        # Interpolation is an affine combination (weights summing to 1), so each level's
        # linear layer runs on its M known points before it rather than on the N after.
        up = []
        for fp, lx, f in zip(self.fp, level_xyz[1:], features[1:]):
            linear, relu = cast(nn.Sequential, fp)
            up.append(relu(three_nn_interpolate(xyz, lx, linear(f))))
        concat = torch.cat([*reversed(up), features[0], xyz], dim=-1)
        expanded = torch.cat([branch(concat) for branch in self.expansion], dim=1)
        return self.head(expanded) + xyz.repeat(1, self.ratio, 1)
