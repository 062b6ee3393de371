"""Reading in chunks keeps memory flat: a file four times larger must not raise the reader's peak RSS.

Inputs are the largest shared LAS file (697 721 points, point format 8 with extra bytes) and
four copies of it side by side (2 790 884 points), built with :func:`pcstream.testing.replicate`
as LAS and LAZ, and converted to binary PLY and Parquet (row groups of 200 000 points). Each
is read in a fresh interpreter in chunks of 200 000 points; the peak resident set (VmHWM)
of reading the large file must be within :data:`SLACK_MIB` of reading the small one's.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pcstream.io import formats, open_reader
from pcstream.testing import replicate

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "las_with_several_extra_byte_bloc.laz"
CHUNK = 200_000
SLACK_MIB = 25
SIZES = {"small": 1, "large": 4}

READ = """
import sys
from pcstream.io import open_reader
n = 0
with open_reader(sys.argv[1]) as reader:
    for chunk in reader.chunks(int(sys.argv[2])):
        n += len(chunk)
hwm = next(line for line in open("/proc/self/status") if line.startswith("VmHWM")).split()[1]
print(n, int(hwm))
"""

pytestmark = pytest.mark.skipif(not SOURCE.exists(), reason=f"shared test data missing: {SOURCE}")


def peak_read(path: Path) -> tuple[int, float]:
    """(points read, peak RSS in MiB) of reading ``path`` in :data:`CHUNK` s in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", READ, str(path), str(CHUNK)], check=True, capture_output=True, text=True)
    points, kib = out.stdout.split()
    return int(points), int(kib) / 1024


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], Path]:
    """(size, suffix) → file; ``small`` holds the source's points once, ``large`` four times."""
    root = tmp_path_factory.mktemp("memory")
    paths = {}
    for size, copies in SIZES.items():
        las = root / f"{size}.las"
        replicate(SOURCE, las, copies, chunk_size=CHUNK)
        paths[size, ".las"] = las
        for suffix in (".laz", ".ply", ".parquet"):
            with open_reader(las) as reader:
                formats.write(root / f"{size}{suffix}", reader.chunks(CHUNK), reader.header)
            paths[size, suffix] = root / f"{size}{suffix}"
    return paths


@pytest.mark.parametrize("suffix", [".las", ".laz", ".ply", ".parquet"])
def test_peak_rss_does_not_grow_with_the_file(inputs: dict[tuple[str, str], Path], suffix: str) -> None:
    small_points, small_peak = peak_read(inputs["small", suffix])
    large_points, large_peak = peak_read(inputs["large", suffix])
    assert (small_points, large_points) == (697_721, 4 * 697_721)
    assert large_peak - small_peak <= SLACK_MIB, (f"{suffix}: peak RSS {small_peak:.0f} MiB for {small_points} points, "
                                                  f"{large_peak:.0f} MiB for {large_points}")
