"""Interop: every format pcstream writes, read back by the tools users have (docs/interop.md).

Each cell writes one cloud with one writer and reads it with one foreign reader: Open3D's
legacy and tensor readers, PCL's programs (pcl-tools), laspy, a lasinfo-style check of the
raw LAS header, numpy and pyarrow. A cell asserts equal values (coordinates to the written
precision, attributes exactly) or, where docs/interop.md documents a loss, exactly that loss,
so the page cannot go stale. Cells skip with a reason when open3d, pcl-tools or the shared
data are missing. PDAL is not tested: no ``pdal`` package in this system's apt sources, and
the PyPI ``pdal`` bindings need a libpdal installed.
"""
from __future__ import annotations

import shutil
import struct
import subprocess
from dataclasses import replace
from pathlib import Path

import laspy
import numpy as np
import pytest

from pcstream.io.base import WriteOptions
from pcstream.io.formats import read, write
from pcstream.io.points import CloudHeader, PointChunk

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "part_scan.laz"
N = 3000  # points per cloud: every cell runs in well under a second


# ---------------------------------------------------------------- sources

def las_source() -> tuple[PointChunk, CloudHeader]:
    """The bundled LAS 1.4 scan (point format 6: intensity, scan_angle int16, gps_time, ...), UTM metres."""
    chunk, header = read(EXAMPLE)
    return chunk.take(slice(0, N)), replace(header, count=N, bounds=None)


def las_rgb_source(shared) -> tuple[PointChunk, CloudHeader]:  # type: ignore[no-untyped-def]
    """A real LAS 1.2 point format 3 tile: 16-bit colour, scan_angle_rank int8."""
    chunk, header = read(shared("las", "simple.las"))
    return chunk, header


def sensor_source() -> tuple[PointChunk, CloudHeader]:
    """What a PCD scan reads as: float32 xyz, uint8 colour, float32 normals and curvature."""
    rng = np.random.default_rng(23)
    xyz = rng.normal(size=(N, 3)).astype(np.float32).astype(np.float64)
    normals = rng.normal(size=(N, 3)).astype(np.float32)
    attrs = {"red": rng.integers(0, 256, N, dtype=np.uint8), "green": rng.integers(0, 256, N, dtype=np.uint8),
             "blue": rng.integers(0, 256, N, dtype=np.uint8), "nx": normals[:, 0], "ny": normals[:, 1],
             "nz": normals[:, 2], "curvature": rng.random(N).astype(np.float32),
             "label": rng.integers(-5, 5, N).astype(np.int32)}
    header = CloudHeader("pcd", N, {k: v.dtype for k, v in attrs.items()}, xyz_dtype=np.dtype(np.float32))
    return PointChunk(xyz, attrs), header


def written(tmp_path: Path, name: str, source: tuple[PointChunk, CloudHeader], **options: object) -> Path:
    path = tmp_path / name
    chunk, header = source
    assert write(path, chunk, like=header, options=WriteOptions(**options)) == len(chunk)  # type: ignore[arg-type]
    return path


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a, b)


def assert_same_cloud(back: PointChunk, chunk: PointChunk) -> None:
    """``back`` (read by pcstream) holds ``chunk``'s coordinates and every attribute, equal."""
    assert same(back.xyz, chunk.xyz)
    for name, values in chunk.attrs.items():
        assert same(back.attrs[name], values), name


# ---------------------------------------------------------------- readers

@pytest.fixture(scope="module")
def o3d():  # type: ignore[no-untyped-def]
    return pytest.importorskip("open3d", reason="open3d is not installed")


def pcl(program: str) -> str:
    path = shutil.which(program)
    if path is None:
        pytest.skip(f"{program} not found (PCL's programs: apt-get install -y pcl-tools)")
    return path


def header_lines_short(path: Path, end: bytes) -> None:
    """Guard before an Open3D read: RPly aborts the whole process on a header line of ≥ 1 024 bytes."""
    head = path.read_bytes().split(end)[0]
    assert max(map(len, head.split(b"\n"))) < 1024


def legacy(o3d, path: Path):  # type: ignore[no-untyped-def]
    header_lines_short(path, b"end_header" if path.suffix == ".ply" else b"\nDATA")
    return o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)


def tensor(o3d, path: Path) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    header_lines_short(path, b"end_header" if path.suffix == ".ply" else b"\nDATA")
    cloud = o3d.t.io.read_point_cloud(str(path))
    return {k: cloud.point[k].numpy() for k in cloud.point}


# ------------------------------------------------- PCD × Open3D

def test_pcd_f8_default_legacy_reads_zeros_tensor_reads_all(tmp_path, o3d):
    """Documented: a float64 source gives F 8 x/y/z, which Open3D's legacy reader reads as zeros."""
    chunk, header = source = las_source()
    path = written(tmp_path, "a.pcd", source)
    assert b"\nSIZE 8 8 8 " in path.read_bytes()[:4096]
    points = np.asarray(legacy(o3d, path).points)
    assert points.shape == (N, 3) and not points.any()
    got = tensor(o3d, path)
    assert same(got.pop("positions"), chunk.xyz)
    assert set(got) == set(header.dims)  # every attribute, each exactly, dtype kept
    for name, values in got.items():
        assert values.dtype == chunk.attrs[name].dtype and same(values[:, 0], chunk.attrs[name]), name


def test_pcd_float32_offset_auto_legacy_reads_shifted(tmp_path, o3d):
    """The recipe for Open3D's legacy reader on UTM data: float32 + offset auto; it sees x - origin."""
    chunk, _ = source = las_source()
    path = written(tmp_path, "a.pcd", source, float32=True, offset_auto=True)
    origin = np.array([float(v) for v in path.read_bytes().split(b"# pcstream_origin ")[1].split(b"\n")[0].split()])
    points = np.asarray(legacy(o3d, path).points)
    assert same(points, (chunk.xyz - origin).astype(np.float32).astype(np.float64))
    assert np.abs(points + origin - chunk.xyz).max() <= 0.0005  # within the source's 1 mm scale
    assert same(read(path)[0].xyz, points + origin)  # pcstream adds the origin back


def test_pcd_float32_source_is_f4_and_open3d_reads_everything(tmp_path, o3d):
    """Fixed: a float32 source is written F 4 (exact), so both Open3D readers get coordinates."""
    chunk, _ = source = sensor_source()
    path = written(tmp_path, "s.pcd", source)
    assert b"\nFIELDS x y z rgb normal_x normal_y normal_z curvature label\nSIZE 4 4 4 4 " in path.read_bytes()[:4096]
    cloud = legacy(o3d, path)
    rgb = np.stack([chunk.attrs[c] for c in ("red", "green", "blue")], axis=1)
    normals = np.stack([chunk.attrs[c] for c in ("nx", "ny", "nz")], axis=1)
    assert same(np.asarray(cloud.points), chunk.xyz)
    assert same(np.asarray(cloud.colors), rgb / 255.0) and same(np.asarray(cloud.normals), normals.astype(np.float64))
    got = tensor(o3d, path)
    assert same(got["positions"], chunk.xyz) and same(got["colors"], rgb) and same(got["normals"], normals)
    assert same(got["curvature"][:, 0], chunk.attrs["curvature"]) and same(got["label"][:, 0], chunk.attrs["label"])
    assert read(path)[0].xyz.tolist() == chunk.xyz.tolist()


def test_pcd_rgba_tensor_drops_alpha(tmp_path, o3d):
    """Documented: Open3D's PCD readers take rgb of an rgba field and drop its alpha."""
    chunk, header = sensor_source()
    alpha = np.arange(N, dtype=np.uint8)
    chunk = PointChunk(chunk.xyz, {**chunk.attrs, "alpha": alpha})
    path = written(tmp_path, "a.pcd", (chunk, replace(header, dims={**header.dims, "alpha": np.dtype(np.uint8)})))
    got = tensor(o3d, path)
    assert "alpha" not in got and same(got["colors"], np.stack([chunk.attrs[c] for c in ("red", "green", "blue")], 1))
    assert same(read(path)[0].attrs["alpha"], alpha)


# ------------------------------------------------- PLY × Open3D

def test_ply_las_colour_open3d(tmp_path, o3d, shared):
    """Fixed: long header comments (the LAS header) are split, so Open3D no longer aborts, and
    16-bit values are written as ``uint16`` (8/16-bit signed as ``int``), types Open3D's tensor
    reader keeps. Documented: the legacy reader divides any colour by 255."""
    chunk, header = source = las_rgb_source(shared)
    path = written(tmp_path, "a.ply", source)
    cloud = legacy(o3d, path)
    rgb = np.stack([chunk.attrs[c] for c in ("red", "green", "blue")], axis=1)
    assert same(np.asarray(cloud.points), chunk.xyz) and same(np.asarray(cloud.colors), rgb / 255.0)
    got = tensor(o3d, path)
    assert same(got.pop("positions"), chunk.xyz) and same(got.pop("colors"), rgb)
    assert set(got) == set(header.dims) - {"red", "green", "blue"}
    for name, values in got.items():
        assert same(values[:, 0], chunk.attrs[name]), name


def test_ply_uint8_colour_and_normals_open3d(tmp_path, o3d):
    chunk, _ = source = sensor_source()
    path = written(tmp_path, "s.ply", source)
    rgb = np.stack([chunk.attrs[c] for c in ("red", "green", "blue")], axis=1)
    normals = np.stack([chunk.attrs[c] for c in ("nx", "ny", "nz")], axis=1)
    cloud = legacy(o3d, path)
    assert same(np.asarray(cloud.points), chunk.xyz) and same(np.asarray(cloud.colors), rgb / 255.0)
    assert same(np.asarray(cloud.normals), normals.astype(np.float64))
    got = tensor(o3d, path)
    assert same(got["positions"], chunk.xyz) and same(got["colors"], rgb) and same(got["normals"], normals)
    assert same(got["curvature"][:, 0], chunk.attrs["curvature"]) and same(got["label"][:, 0], chunk.attrs["label"])


def test_ply_float32_offset_auto_open3d(tmp_path, o3d):
    chunk, _ = source = las_source()
    path = written(tmp_path, "a.ply", source, float32=True, offset_auto=True)
    origin = read(path)[1].meta["pcstream_origin"]
    assert same(np.asarray(legacy(o3d, path).points), (chunk.xyz - origin).astype(np.float32).astype(np.float64))


@pytest.mark.parametrize("make", ["las", "sensor"])
def test_xyz_open3d_reads_coordinates(tmp_path, o3d, make):
    """Fixed: long comments are split (a line over 1 022 characters made Open3D's legacy xyz reader
    read nothing); it skips the comment and names lines and reads x y z only (documented). The
    tensor reader reads nothing, and float32 positions once those lines are stripped."""
    chunk, header = source = las_source() if make == "las" else sensor_source()
    path = written(tmp_path, "a.xyz", source)
    points = np.asarray(legacy(o3d, path).points)
    precision = header.scale / 2 if header.scale is not None else 0.0
    assert points.shape == chunk.xyz.shape and np.all(np.abs(points - chunk.xyz) <= precision)
    assert tensor(o3d, path) == {}  # documented: the tensor reader stops at the first non-number line
    body = [line for line in path.read_text().splitlines() if not line.startswith("#")][1:]
    (tmp_path / "plain.xyz").write_text("\n".join(body) + "\n")  # the recipe: no comment or names line
    got = tensor(o3d, tmp_path / "plain.xyz")
    assert set(got) == {"positions"} and same(got["positions"], points.astype(np.float32))  # float32 positions


# ------------------------------------------------- PCD / PLY × PCL

def _pcl_convert(program: str, args: list[str]) -> None:
    done = subprocess.run([pcl(program), *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize("make", ["las", "sensor"])
def test_pcl_pcd2ply_reads_pcd(tmp_path, make):
    """PCL reads every field of pcstream's PCD (converted to PLY by pcl_pcd2ply, read back here)."""
    chunk, header = source = las_source() if make == "las" else sensor_source()
    path = written(tmp_path, "a.pcd", source)
    _pcl_convert("pcl_pcd2ply", ["-format", "1", str(path), str(tmp_path / "pcl.ply")])
    assert_same_cloud(read(tmp_path / "pcl.ply")[0], chunk)


@pytest.mark.parametrize("mode", ["0", "1", "2"])  # PCL writes ascii / binary / binary_compressed
def test_pcl_convert_pcd_ascii_binary_reads_pcd(tmp_path, mode):
    chunk, _ = source = las_source()
    path = written(tmp_path, "a.pcd", source)
    _pcl_convert("pcl_convert_pcd_ascii_binary", [str(path), str(tmp_path / "pcl.pcd"), mode, "17"])
    back, header = read(tmp_path / "pcl.pcd")
    assert header.meta["pcd_data"] == ("ascii", "binary", "binary_compressed")[int(mode)]
    assert_same_cloud(back, chunk)


@pytest.mark.parametrize("make", ["las", "sensor"])
def test_pcl_ply2pcd_reads_ply(tmp_path, make):
    chunk, _ = source = las_source() if make == "las" else sensor_source()
    path = written(tmp_path, "a.ply", source)
    _pcl_convert("pcl_ply2pcd", ["-format", "1", str(path), str(tmp_path / "pcl.pcd")])
    assert_same_cloud(read(tmp_path / "pcl.pcd")[0], chunk)


# ------------------------------------------------- LAS / LAZ × laspy and a lasinfo-style check

def lasinfo(path: Path) -> dict[str, object]:
    """The public header fields, parsed from the bytes as lasinfo / PDAL's readers.las do."""
    raw = path.read_bytes()
    assert raw[:4] == b"LASF"
    major, minor = raw[24], raw[25]
    (header_size, point_offset, vlr_count, fmt, record_length, legacy_count) = struct.unpack_from("<HIIBHI", raw, 94)
    legacy_by_return = struct.unpack_from("<5I", raw, 111)
    scale, offset = np.array(struct.unpack_from("<3d", raw, 131)), np.array(struct.unpack_from("<3d", raw, 155))
    mx, mn = struct.unpack_from("<6d", raw, 179)[0::2], struct.unpack_from("<6d", raw, 179)[1::2]
    info: dict[str, object] = {"version": (major, minor), "header_size": header_size, "point_offset": point_offset,
                               "fmt": fmt & 0x3F, "compressed": bool(fmt & 0x80), "record_length": record_length,
                               "legacy_count": legacy_count, "legacy_by_return": legacy_by_return, "scale": scale,
                               "offset": offset, "min": np.array(mn), "max": np.array(mx)}
    if minor >= 4:
        info["count"] = struct.unpack_from("<Q", raw, 247)[0]
        info["by_return"] = struct.unpack_from("<15Q", raw, 255)
    at, vlrs = header_size, []
    for _ in range(vlr_count):
        user, record_id, length = struct.unpack_from("<2x16sHH", raw, at)
        vlrs.append((user.rstrip(b"\0"), record_id))
        at += 54 + length
    info["vlrs_end"], info["vlrs"] = at, vlrs
    return info


def check_las(path: Path, chunk: PointChunk) -> laspy.LasData:
    info, las = lasinfo(path), laspy.read(path)
    version = info["version"]
    assert info["header_size"] == {(1, 2): 227, (1, 3): 235, (1, 4): 375}[version]  # type: ignore[index]
    assert info["point_offset"] == info["vlrs_end"]
    fmt = laspy.PointFormat(info["fmt"])  # type: ignore[arg-type]
    extra = sum(d.num_bytes for d in las.point_format.extra_dimensions)
    assert info["record_length"] == fmt.size + extra
    assert (b"laszip encoded", 22204) in info["vlrs"] if path.suffix == ".laz" else not info["compressed"]
    if path.suffix == ".las":
        assert path.stat().st_size >= info["point_offset"] + len(chunk) * info["record_length"]  # type: ignore[operator]
    returns = np.bincount(np.asarray(las.return_number), minlength=16)[1:]
    legacy_ok = info["fmt"] < 6  # type: ignore[operator]
    assert info["legacy_count"] == (len(chunk) if legacy_ok else 0)
    assert list(info["legacy_by_return"]) == (list(returns[:5]) if legacy_ok else [0] * 5)  # type: ignore[call-overload]
    if version >= (1, 4):  # type: ignore[operator]
        assert info["count"] == len(chunk) and list(info["by_return"]) == list(returns[:15])  # type: ignore[call-overload]
    scaled = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    assert same(np.asarray(info["min"]), scaled.min(axis=0)) and same(np.asarray(info["max"]), scaled.max(axis=0))
    assert np.abs(scaled - chunk.xyz).max() <= np.max(np.asarray(info["scale"])) / 2
    return las


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_template_laspy_and_header(tmp_path, suffix):
    chunk, header = source = las_source()
    path = written(tmp_path, f"a{suffix}", source)
    las = check_las(path, chunk)
    assert las.header.point_format.id == 6 and same(np.asarray(las.x), chunk.xyz[:, 0])
    for name, values in chunk.attrs.items():
        assert same(np.asarray(las[name]), values), name


@pytest.mark.parametrize("version", ["1.2", "1.4"])
def test_las_real_rgb_laspy_and_header(tmp_path, shared, version):
    chunk, _ = source = las_rgb_source(shared)
    path = written(tmp_path, "a.laz", source, las_version=version)
    las = check_las(path, chunk)
    assert las.header.version == laspy.header.Version.from_str(version)
    for name in ("red", "green", "blue", "intensity", "classification", "gps_time", "point_source_id"):
        assert same(np.asarray(las[name]), chunk.attrs[name]), name


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_new_layout_colour_and_extra_bytes(tmp_path, suffix):
    """A non-LAS source: uint8 colour is stored ×257 in RGB, other attributes as extra bytes."""
    chunk, _ = source = sensor_source()
    path = written(tmp_path, f"s{suffix}", source)
    las = check_las(path, chunk)
    assert las.header.point_format.id == 7
    for c in ("red", "green", "blue"):
        assert same(np.asarray(las[c]), chunk.attrs[c].astype(np.uint16) * 257)
    for name in ("nx", "ny", "nz", "curvature", "label"):
        assert same(np.asarray(las[name]), chunk.attrs[name]), name


# ------------------------------------------------- text, NPY, Parquet × numpy / pyarrow

@pytest.mark.parametrize("suffix", [".xyz", ".txt", ".csv"])
def test_text_numpy(tmp_path, suffix):
    for chunk, header in (las_source(), sensor_source()):
        path = written(tmp_path, f"a{suffix}", (chunk, header))
        lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
        delimiter = "," if suffix == ".csv" else None
        names = lines[0].split(delimiter)
        table = np.loadtxt(lines[1:], delimiter=delimiter, ndmin=2)
        assert names[:3] == ["x", "y", "z"] and table.shape == (len(chunk), 3 + len(chunk.attrs))
        precision = header.scale / 2 if header.scale is not None else 0.0
        assert np.all(np.abs(table[:, :3] - chunk.xyz) <= precision)
        for name, values in chunk.attrs.items():
            assert same(table[:, names.index(name)].astype(values.dtype), values), name


def test_npy_numpy(tmp_path):
    chunk, _ = source = sensor_source()
    records = np.load(written(tmp_path, "a.npy", source))
    assert records.dtype.names == ("x", "y", "z", *chunk.attrs)
    assert same(np.stack([records[c] for c in "xyz"], axis=1), chunk.xyz)
    for name, values in chunk.attrs.items():
        assert records[name].dtype == values.dtype and same(records[name], values), name


def test_parquet_pyarrow(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow is not installed")
    chunk, _ = source = las_source()
    table = pq.read_table(written(tmp_path, "a.parquet", source))
    assert same(np.stack([table[c].to_numpy() for c in "xyz"], axis=1), chunk.xyz)
    for name, values in chunk.attrs.items():
        assert table[name].to_numpy().dtype == values.dtype and same(table[name].to_numpy(), values), name


# ------------------------------------------------- the comment split itself

def test_long_comments_split_and_joined(tmp_path):
    """pcstream_las / pcstream_crs / pcstream_dims longer than a line are split and read back whole."""
    chunk, header = las_source()
    wkt = "PROJCS[" + "x" * 5000 + "]"
    many = {f"attribute_number_{i}": np.full(N, i, np.int32) for i in range(40)}
    chunk = PointChunk(chunk.xyz, {**chunk.attrs, **many})
    header = replace(header, crs_wkt=wkt, dims={**header.dims, **{k: np.dtype(np.int32) for k in many}})
    for suffix, end in ((".ply", b"end_header"), (".pcd", b"\nDATA")):
        path = written(tmp_path, f"a{suffix}", (chunk, header))
        header_lines_short(path, end)
        back, got = read(path)
        assert got.crs_wkt == wkt and got.meta["pcstream_las"] == header.meta["pcstream_las"] and got.dims == header.dims
        assert same(back.attrs["attribute_number_39"], many["attribute_number_39"])
