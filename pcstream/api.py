"""The functions ``import pcstream`` gives: each takes points as an ``(N, 3)`` array, a laspy
``LasData``, an Open3D ``PointCloud`` (legacy or tensor) or a file path, and returns points
of the kind it was given (a path gives an ``(N, 3) float64`` array). The array-level
algorithms they call live in :mod:`pcstream.denoising` and :mod:`pcstream.upsampling`;
heavy dependencies load on first call.
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeVar, overload

import numpy as np

from pcstream._typing import FloatArray, PathLikeStr
from pcstream.interop import points_of

if TYPE_CHECKING:
    from pcstream.engine.options import RunOptions
    from pcstream.io.base import WriteOptions
    from pcstream.io.points import CloudHeader, PointChunk
    from pcstream.meshio import Mesh

__all__ = ["denoise", "smooth", "upsample", "evaluate", "write", "run"]

PointsT = TypeVar("PointsT")


@overload
def denoise(points: str | os.PathLike[str], *, sensor: Sequence[float] | None = ..., spacing: float | None = ...,
            thin: bool = ..., threads: int = ...) -> FloatArray: ...
@overload
def denoise(points: PointsT, *, sensor: Sequence[float] | None = ..., spacing: float | None = ...,
            thin: bool = ..., threads: int = ...) -> PointsT: ...
def denoise(points: Any, *, sensor: Sequence[float] | None = None, spacing: float | None = None, thin: bool = False,
            threads: int = 1) -> Any:
    """TPDn: the points judged valid, an exact subset in input order, attributes kept.

    sensor: (3,) the scanner's position for a single sensor frame (the spacing is then
    judged per range). spacing: the dataset's reference spacing (default: these points').
    thin: also thin flat, redundant regions. For the keep mask and per-point noise scores,
    call :func:`pcstream.denoising.denoise` on the array.
    """
    from pcstream.denoising.tpdn import denoise as tpdn

    given = points_of("points", points)
    viewpoint = None if sensor is None else np.asarray(sensor, dtype=np.float64)
    result = tpdn(given.xyz, sensor=viewpoint, spacing=spacing, thin=thin, threads=threads)
    return given.subset(result.keep)


@overload
def smooth(points: str | os.PathLike[str], *, noise: float | None = ..., spacing: float | None = ...,
           threads: int = ...) -> FloatArray: ...
@overload
def smooth(points: PointsT, *, noise: float | None = ..., spacing: float | None = ..., threads: int = ...) -> PointsT: ...
def smooth(points: Any, *, noise: float | None = None, spacing: float | None = None, threads: int = 1) -> Any:
    """Feature-preserving smoothing: the same points, row for row, moved onto their surface.

    noise: the noise level in coordinate units (default: measured on the points). spacing:
    the median nearest-neighbour distance (default: the points' own). The per-point moves
    and noise estimates come from :func:`pcstream.denoising.smooth.smooth` on the array.
    """
    from pcstream.denoising.smooth import smooth as smooth_xyz

    given = points_of("points", points)
    return given.moved(smooth_xyz(given.xyz, noise=noise, spacing=spacing, threads=threads).xyz)


@overload
def upsample(points: str | os.PathLike[str], ratio: float = ..., *, target_count: int | None = ...,
             device: str = ..., weights: PathLikeStr | None = ..., threads: int | None = ..., seed: int = ...,
             model: str = ..., refine: bool = ..., spread: bool = ..., even: bool = ...) -> FloatArray: ...
@overload
def upsample(points: PointsT, ratio: float = ..., *, target_count: int | None = ..., device: str = ...,
             weights: PathLikeStr | None = ..., threads: int | None = ..., seed: int = ..., model: str = ...,
             refine: bool = ..., spread: bool = ..., even: bool = ...) -> PointsT: ...
def upsample(points: Any, ratio: float = 4.0, *, target_count: int | None = None, device: str = "cpu",
             weights: PathLikeStr | None = None, threads: int | None = None, seed: int = 0, model: str = "punet",
             refine: bool = True, spread: bool = True, even: bool = False) -> Any:
    """PU-Net upsampling: the inputs, then the new points (round(ratio·N) in all, or
    ``target_count``); each new point takes its nearest input's attributes. Needs the
    ``upsample`` extra (torch). Options as in :func:`pcstream.upsampling.generate`."""
    from pcstream.extras import require

    require("torch", "PU-Net upsampling")
    from pcstream.upsampling.infer import upsample as upsample_xyz

    given = points_of("points", points)
    dense = upsample_xyz(given.xyz, ratio, target_count=target_count, device=device, weights=weights,
                         threads=threads, seed=seed, model=model, refine=refine, spread=spread, even=even)
    return given.extended(dense)


def evaluate(pred: Any, gt_points: Any = None, gt_mesh: Mesh | PathLikeStr | None = None, *,
             resample: int | None = None, drop_invalid: bool = False) -> dict[str, Any]:
    """Every metric of ``pred`` that the given ground truth allows (see
    :func:`pcstream.evaluation.evaluate`); ``pred`` and ``gt_points`` in any kind of points,
    ``gt_mesh`` a :class:`~pcstream.meshio.Mesh` or a mesh file."""
    from pcstream.evaluation import evaluate as evaluate_xyz

    def xyz(name: str, value: Any) -> Any:
        return value if value is None or isinstance(value, (str, os.PathLike)) else points_of(name, value).xyz

    return evaluate_xyz(xyz("pred", pred), xyz("gt_points", gt_points), gt_mesh, resample=resample,
                        drop_invalid=drop_invalid)


def write(path: PathLikeStr, points: Any, *, like: CloudHeader | None = None, options: WriteOptions | None = None,
          **attrs: Any) -> int:
    """Write ``points`` to ``path`` (format by extension), atomically; the number written.

    points: a :class:`~pcstream.io.PointChunk` (with ``like``, its source's header, to keep a
    LAS file's point format, scales, CRS and VLRs), an ``(N, 3)`` array, a LasData or an
    Open3D PointCloud. attrs: per-point ``(N,)`` or ``(N, k)`` arrays by attribute name
    (``intensity``, ``classification``, ``red``/``green``/``blue``, any other name), added to
    the points' own. options: how to store them (:class:`~pcstream.io.WriteOptions`).
    """
    from pcstream.io import WriteOptions, formats
    from pcstream.io.points import CloudHeader, PointChunk

    quantisation: dict[str, Any] = {}
    if isinstance(points, PointChunk):
        chunk = points
    else:
        given = points_of("points", points)
        chunk, quantisation = PointChunk(given.xyz, given.attributes()), given.quantisation()
    if attrs:
        chunk = PointChunk(chunk.xyz, {**chunk.attrs, **{k: np.asarray(v) for k, v in attrs.items()}})
    dims = {k: np.dtype((v.dtype, v.shape[1:])) if v.ndim > 1 else v.dtype for k, v in chunk.attrs.items()}
    if like is None:
        bounds = (chunk.xyz.min(axis=0), chunk.xyz.max(axis=0)) if len(chunk) else None
        like = CloudHeader(format="npy", count=len(chunk), dims=dims, bounds=bounds, **quantisation)
    elif attrs:
        like = dataclasses.replace(like, dims={**like.dims, **{k: dims[k] for k in attrs}})
    return formats.write(path, chunk, like, options or WriteOptions())


def run(src: PathLikeStr | Sequence[PathLikeStr], dst: PathLikeStr, *, client: Any = None,
        options: RunOptions | None = None, **overrides: Any) -> dict[str, Any]:
    """The out-of-core engine: process ``src`` (one file, or several forming one dataset) into
    ``dst``; returns the run's report. See :func:`pcstream.engine.run`.

    client: a ``distributed.Client`` to run on; default: the current default client when
    there is one, else (scheduler "local") a LocalCluster sized to the memory budget.
    options / overrides: :class:`~pcstream.engine.options.RunOptions` fields by name
    (``stages``, ``memory``, ``workers``, ``scheduler``, ...).
    """
    from pcstream.engine import run as run_engine

    return run_engine(src, dst, client=client, options=options, **overrides)
