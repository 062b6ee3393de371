"""Make the bundled example: a simulated terrestrial scan of a machined part, as LAZ.

A procedural part from :mod:`pcstream.parts`, 2 m across, is "scanned" from four stations
by ray casting (so the cloud has occlusions and density falloff like a real scan), with
Gaussian range noise and a few percent of stray returns, placed in UTM zone 10N (EPSG:32610)
and written with a 1 mm scale. Deterministic: the same command writes the same bytes.

    python examples/make_example.py examples/data/part_scan.laz
"""
from __future__ import annotations

import argparse

import numpy as np
import open3d as o3d
from pyproj import CRS

import pcstream
from pcstream.parts import procedural_part
from pcstream.synth import add_outliers

ORIGIN = np.array([553_000.0, 4_182_000.0, 12.0])  # metres, EPSG:32610
SIZE = 2.0  # metres across the part's bounding sphere
STATIONS = np.array([[4.0, 0.5, 1.5], [-3.5, 2.5, 1.8], [0.5, -4.0, 2.2], [-1.0, -1.5, 4.5]])
RANGE_NOISE = 0.004  # metres, 1-sigma along the beam
STRAY_FRACTION = 0.03
SEED = 7


def scan_rays(station: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, 6)`` rays from ``station`` towards random points of the part's bounding sphere."""
    targets = rng.normal(size=(n, 3))
    targets *= (rng.random((n, 1)) ** (1 / 3)) / np.linalg.norm(targets, axis=1, keepdims=True)
    directions = targets - station
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return np.hstack([np.broadcast_to(station, (n, 3)), directions])


def simulate_scan(rays_per_station: int = 40_000) -> pcstream.PointChunk:
    mesh = procedural_part("stack", SEED)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    rng = np.random.default_rng(SEED)
    xyz, intensity, source = [], [], []
    for index, station in enumerate(STATIONS):
        rays = scan_rays(station, rng, rays_per_station)
        hits = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t = hits["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        normals = hits["primitive_normals"].numpy()[hit].astype(np.float64)
        ranges = t[hit] + rng.normal(0.0, RANGE_NOISE / SIZE * 2, hit.sum())
        xyz.append(rays[hit, :3] + rays[hit, 3:] * ranges[:, None])
        incidence = np.abs(np.einsum("ij,ij->i", normals, rays[hit, 3:]))
        intensity.append((incidence * 50_000 + 5_000).astype(np.uint16))
        source.append(np.full(hit.sum(), index + 1, np.uint16))
    points = add_outliers(np.concatenate(xyz), STRAY_FRACTION, seed=SEED).points
    return pcstream.PointChunk(points * (SIZE / 2) + ORIGIN, {
        "intensity": np.concatenate(intensity),
        "point_source_id": np.concatenate(source),
        "classification": np.ones(len(points), np.uint8),
        "return_number": np.ones(len(points), np.uint8),
        "number_of_returns": np.ones(len(points), np.uint8),
    })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", help="output .laz path")
    args = parser.parse_args()
    chunk = simulate_scan()
    header = pcstream.CloudHeader(
        format="synthetic", count=len(chunk), dims={k: v.dtype for k, v in chunk.attrs.items()},
        bounds=(chunk.xyz.min(axis=0), chunk.xyz.max(axis=0)), scale=np.full(3, 0.001),
        crs_wkt=CRS.from_epsg(32610).to_wkt())
    count = pcstream.write(args.output, chunk, like=header)
    print(f"{args.output}: {count:,} points")


if __name__ == "__main__":
    main()
