"""The engine's example scripts run on a real scan and the bundled example, and say what they did."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import laspy
import pytest

from pcstream.engine.report import summary

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
INPUTS = {"simple.las": ROOT.parent / "shared" / "data" / "las" / "simple.las",
          "part_scan.laz": EXAMPLES / "data" / "part_scan.laz"}


def _example(script: str, src: Path, dst: Path, *args: str) -> tuple[int, int]:
    """Run ``script`` on ``src``; the (in, out) point counts its summary prints."""
    if not src.exists():
        pytest.skip(f"input missing: {src}")
    out = subprocess.run([sys.executable, str(EXAMPLES / script), str(src), str(dst), *args],
                         check=True, capture_output=True, text=True, timeout=300)
    first = out.stdout.splitlines()[0]
    match = re.match(r"([\d,]+) points in, ([\d,]+) out", first)
    assert match, out.stdout
    return int(match.group(1).replace(",", "")), int(match.group(2).replace(",", ""))


@pytest.mark.parametrize("name", sorted(INPUTS))
def test_run_scan_passes_every_point_through(tmp_path: Path, name: str) -> None:
    dst = tmp_path / f"out{INPUTS[name].suffix}"
    n_in, n_out = _example("run_scan.py", INPUTS[name], dst, "--memory", "768MiB")
    with laspy.open(INPUTS[name]) as src, laspy.open(dst) as out:
        assert n_in == n_out == src.header.point_count == out.header.point_count


@pytest.mark.parametrize("name", sorted(INPUTS))
def test_run_on_cluster_drops_outliers_on_its_own_cluster(tmp_path: Path, name: str) -> None:
    dst = tmp_path / f"out{INPUTS[name].suffix}"
    n_in, n_out = _example("run_on_cluster.py", INPUTS[name], dst)
    with laspy.open(dst) as out:
        assert 0.9 * n_in < n_out == out.header.point_count < n_in


def test_summary_states_the_report() -> None:
    report = {"input_points": 1000, "output_points": 990, "outputs": {"o.las": 990},
              "stages": {"sor": {"seconds": 1.25, "input": 1000, "removed": 10, "generated": 0}},
              "tiles": {"tasks": 4, "resumed": 1, "retries": 0}, "deduplicated_generated": 0, "surplus_generated": 0,
              "seconds": {"planning": 0.5, "tiling": 1.0}, "peak_rss_bytes": {"processes": {"a": 2**20, "b": 2**21},
                                                                             "total": 3 * 2**20}}
    assert summary(report).splitlines() == [
        "1,000 points in, 990 out (o.las: 990)",
        "  sor: 10 noise, 0 generated, 1.2 task-seconds",
        "tiles: 4 tasks, 1 resumed, 0 retried; 0 seam duplicates dropped",
        "wall seconds: planning 0.5, tiling 1.0 (a stage's task-seconds are summed over its tasks, which run in "
        "parallel)",
        "peak memory: 3 MiB summed over 2 process(es)",
    ]
    exact = {**report, "surplus_generated": 1234}  # an upsampling run asked for an exact count
    assert summary(exact).splitlines()[2] == ("tiles: 4 tasks, 1 resumed, 0 retried; 0 seam duplicates dropped, "
                                              "1,234 surplus generated points thinned")
