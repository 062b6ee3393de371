"""The default stages (tpdn, smooth, punet) through the engine on a real crop with at least 8 tiles:
counts add up, generated points carry the synthetic flag, nothing lands outside the input
bounds grown by the halo."""
from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcstream.engine import run
from pcstream.testing import crop

LONE_STAR = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "lone-star.laz"
# A strip of lone-star.laz (about 4 250 points per m², halo 0.55 m) around its median: 4 m
# long cut in 8 tiles of 0.5 m, 0.25 m wide (narrower than the halo, so tiles grow in x
# only): about 4 300 points and 3 x that in rows, PU-Net's CPU time staying near 20 s.
STRIP = (4.0, 0.25)


@pytest.fixture(scope="module")
def default_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    if not LONE_STAR.exists():
        pytest.skip(f"shared test data missing: {LONE_STAR}")
    tmp = tmp_path_factory.mktemp("stages")
    src = tmp / "crop.las"
    crop(LONE_STAR, src, size=STRIP)
    report = run(src, tmp / "out.las", tile_points=550, scheduler="sync", memory="2GiB", quiet=True)
    return src, tmp / "out.las", report


def test_default_stages_counts_add_up_over_at_least_8_tiles(default_run: tuple[Path, Path, dict]) -> None:
    src, out, report = default_run
    n_in = laspy.read(src).header.point_count
    assert report["tiles"]["tasks"] >= 8 and report["input_points"] == n_in
    stages = report["stages"]
    assert list(stages) == ["tpdn", "smooth", "punet"]
    assert stages["smooth"]["removed"] == stages["smooth"]["generated"] == 0
    expected = n_in - stages["tpdn"]["removed"] + stages["punet"]["generated"] - report["deduplicated_generated"]
    assert report["output_points"] == expected == laspy.read(out).header.point_count
    assert stages["punet"]["generated"] >= 2 * (n_in - stages["tpdn"]["removed"])


def test_generated_points_and_only_they_are_synthetic(default_run: tuple[Path, Path, dict]) -> None:
    src, out, report = default_run
    original, result = laspy.read(src), laspy.read(out)
    assert not np.asarray(original.synthetic).any()
    synthetic = np.asarray(result.synthetic, bool)
    assert synthetic.sum() == report["stages"]["punet"]["generated"] - report["deduplicated_generated"]
    kept = np.c_[result.x, result.y, result.z][~synthetic]
    assert len(kept) == len(original.points) - report["stages"]["tpdn"]["removed"]
    # smoothing moves each kept point by at most a few noise levels (this scan: ~1 spacing)
    moved, _ = cKDTree(np.c_[original.x, original.y, original.z]).query(kept)
    assert np.median(moved) < 0.5 * report["spacing"] and moved.max() < 5 * report["spacing"]


def test_no_output_point_lies_outside_the_input_bounds_grown_by_the_halo(default_run: tuple[Path, Path, dict]) -> None:
    src, out, report = default_run
    original, result = laspy.read(src), laspy.read(out)
    lo, hi = np.asarray(original.header.mins), np.asarray(original.header.maxs)
    xyz = np.c_[result.x, result.y, result.z]
    margin = report["halo"] + 1e-9
    assert (xyz >= lo - margin).all() and (xyz <= hi + margin).all()
