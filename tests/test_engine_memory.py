"""Memory: the job's summed peak RSS stays under --memory and flat in the input size; a budget
that cannot hold one minimal tile is refused before any work."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pcstream.engine import RunOptions
from pcstream.engine.plan import MIB, make_plan, survey
from pcstream.errors import InputError
from pcstream.stages import get_stage
from pcstream.testing import replicate

# each run in a fresh interpreter: VmHWM counts from the process start, so pytest's own memory stays out
RUN = """
import json, sys
from pcstream.engine import run
if __name__ == "__main__":
    report = run(sys.argv[1], sys.argv[2], stages=("none",), memory="512MiB", quiet=True)
    print(json.dumps({"points": report["output_points"], "peaks": report["peak_rss_bytes"]}))
"""


def _summed_peak(src: Path, dst: Path) -> tuple[int, dict[str, int], int]:
    """(points written, peak RSS per process, their sum) of a LocalCluster identity run."""
    out = subprocess.run([sys.executable, "-c", RUN, str(src), str(dst)], check=True, capture_output=True, text=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return result["points"], result["peaks"]["processes"], result["peaks"]["total"]


@pytest.mark.slow
def test_summed_peak_rss_stays_under_budget_and_flat_in_input_size(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")  # 110,000 points
    peaks = {}
    for copies in (12, 46):  # 1.32 M and 5.06 M points
        path = tmp_path / f"x{copies}.las"
        replicate(src, path, copies)
        points, processes, total = _summed_peak(path, tmp_path / "out.las")
        assert points == copies * 110_000
        assert len(processes) >= 2  # the client and at least one worker process
        assert total < 512 * MIB, processes
        peaks[copies] = total
        path.unlink()
    assert abs(peaks[46] / peaks[12] - 1) <= 0.15, peaks


def test_a_budget_below_one_minimal_tile_is_refused_naming_what_it_needs(shared) -> None:
    sv = survey([str(shared("las", "autzen_trim.laz"))])
    stages = [get_stage("none")]
    with pytest.raises(InputError, match=r"memory: 200MiB is too small for one minimal tile of 2,048 points") as info:
        make_plan(sv, stages, RunOptions(stages=("none",), memory="200MiB"), cores=2)
    need = int(re.search(r"needs at least ([\d,]+) MiB", str(info.value)).group(1).replace(",", ""))
    assert 200 < need < 1024
    plan = make_plan(sv, stages, RunOptions(stages=("none",), memory=f"{need + 1}MiB", workers=1, threads=1), cores=2)
    assert plan.est_total <= plan.budget and len(plan.tasks) >= 1
