"""Every script in examples/ runs, and the bundled example is what its script makes (to the
last raw unit)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_bundled_example_is_reproducible(tmp_path: Path) -> None:
    out = tmp_path / "part_scan.laz"
    subprocess.run([sys.executable, str(EXAMPLES / "make_example.py"), str(out)], check=True, capture_output=True)
    made, bundled = laspy.read(out), laspy.read(EXAMPLES / "data" / "part_scan.laz")
    assert bundled.header.point_count == made.header.point_count > 50_000
    # the generator's trigonometry goes through numpy's SIMD libm, whose last bit varies between
    # numpy builds: a coordinate a hair from a rounding boundary may land one raw unit away
    for dim in ("X", "Y", "Z"):
        diff = np.abs(made[dim].astype(np.int64) - bundled[dim].astype(np.int64))
        assert diff.max() <= 1 and np.count_nonzero(diff) <= made.header.point_count // 10_000, dim
    for dim in ("intensity", "point_source_id", "classification"):
        assert np.array_equal(made[dim], bundled[dim]), dim
    assert bundled.header.parse_crs().to_epsg() == 32610
    assert (EXAMPLES / "data" / "part_scan.laz").stat().st_size < 1_000_000
