"""The public API in pcstream/__init__.py: small, lazy, and each name does what it says."""
from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np

import pcstream

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_import_is_light() -> None:
    code = "import sys, pcstream; print(any(m in sys.modules for m in ('torch', 'open3d', 'distributed')))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


def test_all_names_resolve() -> None:
    for name in pcstream.__all__:
        assert getattr(pcstream, name) is not None, name


def test_denoise_and_upsample_are_callable_before_and_after_submodule_imports() -> None:
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.random((2000, 2)), rng.normal(0, 1e-3, 2000)])
    first = pcstream.denoise(plane)
    importlib.import_module("pcstream.denoising.tpdn")  # binds the package on pcstream; it must stay callable

    assert np.array_equal(pcstream.denoise(plane).keep, first.keep)
    assert first.keep.shape == (2000,) and first.keep.mean() > 0.95
    dense = pcstream.upsample(plane[:512], target_count=1000)
    assert dense.shape == (1000, 3)


def test_read_write_round_trip(shared, tmp_path: Path) -> None:
    points, header = pcstream.read(shared("las", "simple.las"))
    out = tmp_path / "copy.laz"
    assert pcstream.write(out, points, like=header) == 1065
    with pcstream.open(out) as reader:
        assert reader.count == 1065
        again = pcstream.PointChunk.concat(reader.chunks(100))
    assert np.array_equal(again.xyz, points.xyz)


def test_evaluate_denoiser_example_runs(shared) -> None:
    mesh = shared("meshes", "pugan-test", "camel.off")
    out = subprocess.run([sys.executable, str(EXAMPLES / "evaluate_denoiser.py"), str(mesh)],
                         capture_output=True, text=True, check=True).stdout
    assert out.count("==") == 3 and "TPDn" in out and "p2f_mean" in out


def test_denoise_depth_frame_example_keeps_the_far_table(shared, tmp_path: Path) -> None:
    frame = shared("scans", "table_scene_mug_stereo_textured.pcd")
    out = subprocess.run([sys.executable, str(EXAMPLES / "denoise_depth_frame.py"), str(frame), str(tmp_path / "c.pcd")],
                         capture_output=True, text=True, check=True).stdout
    far = next(line.split() for line in out.splitlines() if line.split()[:1] == ["4"])
    assert float(far[2].rstrip("%")) < 5.0 < float(far[3].rstrip("%"))  # per range / one spacing
    points, header = pcstream.read(tmp_path / "c.pcd")
    assert 0.95 * 209_280 < len(points.xyz) < 209_280 and header.meta["sensor_frame"] is True
