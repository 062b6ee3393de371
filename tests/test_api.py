"""The public API in pcstream/__init__.py: small, lazy, and each name does what it says."""
from __future__ import annotations

import importlib
import inspect
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pcstream
import pcstream.denoising

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_import_is_light() -> None:
    code = "import sys, pcstream; print(any(m in sys.modules for m in ('torch', 'open3d', 'distributed')))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


def test_all_names_resolve() -> None:
    for name in pcstream.__all__:
        assert getattr(pcstream, name) is not None, name


def test_denoise_and_upsample_are_functions_before_and_after_submodule_imports() -> None:
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.random((2000, 2)), rng.normal(0, 1e-3, 2000)])
    first = pcstream.denoise(plane)
    importlib.import_module("pcstream.denoising.tpdn")
    importlib.import_module("pcstream.upsampling.infer")

    assert inspect.isfunction(pcstream.denoise) and inspect.isfunction(pcstream.upsample)
    assert np.array_equal(pcstream.denoise(plane), first)
    keep = pcstream.denoising.denoise(plane).keep  # the array-level result: mask and scores
    assert np.array_equal(first, plane[keep]) and keep.mean() > 0.95
    dense = pcstream.upsample(plane[:512], target_count=1000)
    assert dense.shape == (1000, 3) and np.array_equal(dense[:512], plane[:512])


def test_star_import_does_not_shadow_builtins() -> None:
    namespace: dict[str, object] = {}
    exec("from pcstream import *", namespace)
    assert "open" not in namespace and callable(namespace["denoise"])
    assert callable(pcstream.open)


def test_package_ships_py_typed() -> None:
    assert (Path(pcstream.__file__).parent / "py.typed").is_file()


USER_SCRIPT = """
import numpy as np
import pytest
import pcstream

xyz = np.zeros((10, 3))
kept = pcstream.denoise(xyz)
dense = pcstream.upsample(kept, ratio=2.0)
from_file = pcstream.smooth("scan.laz")
count: int = pcstream.write("out.ply", dense)
report: dict = pcstream.run("in.laz", "out.laz", memory="2GiB")
reveal_type(pcstream.denoise)
reveal_type(pcstream.run)
reveal_type(kept)
reveal_type(from_file)
"""


def test_a_users_script_type_checks_with_real_signatures(tmp_path: Path) -> None:
    script = tmp_path / "user.py"
    script.write_text(USER_SCRIPT)
    out = subprocess.run([sys.executable, "-m", "mypy", "--ignore-missing-imports", "--no-incremental",
                          "--cache-dir", str(tmp_path / "cache"), str(script)], capture_output=True, text=True)
    revealed = [line.split("Revealed type is ")[1] for line in out.stdout.splitlines() if "Revealed type" in line]
    assert len(revealed) == 4, out.stdout
    assert revealed[0].startswith('"Overload(def') and "Module" not in revealed[0]
    assert revealed[1].startswith('"def (src:') and revealed[1].endswith("-> dict[str, Any]\"")
    assert "ndarray" in revealed[2] and "ndarray" in revealed[3]
    assert "error" not in out.stdout.replace("reveal_type", ""), out.stdout


def _plane(n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.random((n, 2)) * 10, rng.normal(0, 0.002, n)])
    xyz[:30] += rng.normal(0, 2.0, (30, 3))  # far outliers
    return xyz


def test_laspy_in_laspy_out_keeps_records_exactly(shared) -> None:
    laspy = pytest.importorskip("laspy")
    las = laspy.read(shared("las", "autzen_trim.laz"))
    las = laspy.LasData(las.header, las.points[:4000])
    kept = pcstream.denoise(las)
    keep = pcstream.denoising.denoise(np.column_stack([las.x, las.y, las.z])).keep
    assert isinstance(kept, laspy.LasData) and kept.header.point_count == keep.sum() == len(kept.points)
    assert np.array_equal(kept.points.array, las.points.array[keep])  # raw records, every field
    assert kept.header.point_format.id == las.header.point_format.id and kept.header.scales.tolist() == las.header.scales.tolist()
    dense = pcstream.upsample(kept, ratio=2.0)
    n = len(kept.points)
    assert len(dense.points) == 2 * n and np.array_equal(dense.points.array[:n], kept.points.array)
    assert np.asarray(dense.synthetic)[n:].all() and not np.asarray(dense.synthetic)[:n].any()
    assert set(np.asarray(dense.classification)[n:]) <= set(np.asarray(kept.classification))


def test_open3d_legacy_and_tensor_in_same_kind_out() -> None:
    o3d = pytest.importorskip("open3d")
    xyz = _plane()
    colours = np.random.default_rng(1).integers(0, 256, (len(xyz), 3)) / 255
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    legacy.colors = o3d.utility.Vector3dVector(colours)
    keep = pcstream.denoising.denoise(xyz).keep
    kept = pcstream.denoise(legacy)
    assert isinstance(kept, o3d.geometry.PointCloud)
    assert np.array_equal(np.asarray(kept.points), xyz[keep]) and np.array_equal(np.asarray(kept.colors), colours[keep])
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    tensor.point.intensity = o3d.core.Tensor(np.arange(len(xyz), dtype=np.float32)[:, None])
    smoothed = pcstream.smooth(tensor)
    assert isinstance(smoothed, o3d.t.geometry.PointCloud) and smoothed.point.positions.shape[0] == len(xyz)
    assert np.array_equal(smoothed.point.intensity.numpy()[:, 0], np.arange(len(xyz)))
    assert not np.array_equal(smoothed.point.positions.numpy(), xyz)


def test_write_takes_plain_arrays_and_attributes(tmp_path: Path) -> None:
    xyz = _plane(500)
    intensity = np.arange(500, dtype=np.uint16)
    assert pcstream.write(tmp_path / "a.ply", xyz) == 500
    assert pcstream.write(tmp_path / "b.las", xyz, intensity=intensity, classification=np.full(500, 2, np.uint8)) == 500
    chunk, header = pcstream.read(tmp_path / "b.las")
    assert np.array_equal(chunk.attrs["intensity"], intensity) and set(chunk.attrs["classification"]) == {2}
    assert np.abs(chunk.xyz - xyz).max() <= header.scale.max() / 2 + 1e-12
    assert np.array_equal(pcstream.read(tmp_path / "a.ply")[0].xyz, xyz)


def test_write_open3d_colours_read_back_by_open3d(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    xyz = _plane(400)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.colors = o3d.utility.Vector3dVector(np.random.default_rng(2).integers(0, 256, (400, 3)) / 255)
    cloud.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (400, 1)))
    pcstream.write(tmp_path / "c.ply", cloud)
    back = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    assert np.array_equal(np.asarray(back.points), xyz)
    assert np.array_equal(np.asarray(back.colors), np.asarray(cloud.colors))
    assert np.array_equal(np.asarray(back.normals), np.asarray(cloud.normals))


@pytest.mark.parametrize("bad, message", [
    (5, "got int"), (np.zeros((0, 3)), "at least one point"), (np.zeros((4, 2)), "shape (4, 2)"),
    ("missing.las", "missing.las"),
])
def test_bad_points_name_the_problem(bad: object, message: str) -> None:
    with pytest.raises((TypeError, ValueError), match=re.escape(message)):
        pcstream.denoise(bad)


def test_empty_open3d_cloud_and_laspy_are_refused() -> None:
    o3d = pytest.importorskip("open3d")
    laspy = pytest.importorskip("laspy")
    with pytest.raises(ValueError, match="empty PointCloud"):
        pcstream.smooth(o3d.geometry.PointCloud())
    with pytest.raises(ValueError, match="empty PointCloud"):
        pcstream.smooth(o3d.t.geometry.PointCloud())
    with pytest.raises(ValueError, match="empty LasData"):
        pcstream.denoise(laspy.create(point_format=3))


def test_dask_arrays_are_refused_not_computed() -> None:
    da = pytest.importorskip("dask.array")
    with pytest.raises(TypeError, match="dask array"):
        pcstream.denoise(da.zeros((100, 3)))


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


def test_file_urls_are_paths_and_other_urls_or_buffers_are_refused(tmp_path: Path) -> None:
    import io

    url = (EXAMPLES / "data" / "part_scan.laz").as_uri()
    chunk, header = pcstream.read(url)
    assert header.count == len(chunk) == 102_500
    assert pcstream.write((tmp_path / "a.npy").as_uri(), chunk.xyz[:10]) == 10 and (tmp_path / "a.npy").exists()
    with pytest.raises(pcstream.InputError, match="only local paths and file:// URLs"):
        pcstream.read("s3://bucket/scan.laz")
    with pytest.raises(TypeError, match="got BytesIO .*laspy.read"):
        pcstream.read(io.BytesIO(b"LASF"))  # type: ignore[arg-type]
