"""Sensor frames: TPDn judges each point's spacing against its range from the sensor, so the
far part of a depth frame is not taken for noise; the engine finds the sensor in an
organised PCD's VIEWPOINT (or ``--sensor-origin``) and tiles reproduce the untiled result."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pcstream.cli import main
from pcstream.denoising.tpdn import denoise, reference_spacing
from pcstream.engine import RunOptions, run
from pcstream.engine.plan import make_plan, survey
from pcstream.engine.sensor import parse_sensor_origin, range_reach, resolve_sensor
from pcstream.engine.spacing import nearest_distances
from pcstream.errors import InputError
from pcstream.info import describe, format_description
from pcstream.io import read
from pcstream.io.pcd import frame_origin
from pcstream.stages import get_stage

TABLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "scans" / "table_scene_mug_stereo_textured.pcd"
WIDTH, HEIGHT = 160, 120


def wall_frame(seed: int = 0, outliers: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """A depth camera at the origin looking along +z at the wall z = 2.5 + x (ranges 1.8 to
    6.2 m, one pixel per 6.3 mrad): (W·H, 3) points, row by row, with 0.2 % range noise,
    and (W·H,) bool flying pixels, pushed 3-10 % along their ray."""
    rng = np.random.default_rng(seed)
    ax, ay = np.meshgrid(np.linspace(-0.5, 0.5, WIDTH), np.linspace(-0.4, 0.4, HEIGHT))
    ray = np.stack([np.tan(ax), np.tan(ay), np.ones_like(ax)], -1).reshape(-1, 3)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    t = 2.5 / (ray[:, 2] - ray[:, 0]) * (1 + 0.002 * rng.standard_normal(len(ray)))
    flying = rng.random(len(t)) < outliers
    t[flying] *= 1 + rng.choice([-1, 1], int(flying.sum())) * rng.uniform(0.03, 0.1, int(flying.sum()))
    return ray * t[:, None], flying


def write_frame(path: Path, xyz: np.ndarray, viewpoint: tuple[float, float, float], *, height: int = HEIGHT) -> Path:
    """``xyz`` as a binary float32 PCD, organised ``len / height`` x ``height``, taken from ``viewpoint``."""
    n = len(xyz)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n // height}\n"
            f"HEIGHT {height}\nVIEWPOINT {' '.join(map(str, viewpoint))} 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    path.write_bytes(head.encode() + np.asarray(xyz, "<f4").tobytes())
    return path


def far_quartile(xyz: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    distance = np.linalg.norm(xyz - sensor, axis=1)
    return distance > np.quantile(distance, 0.75)


def test_a_frame_judged_by_range_keeps_its_far_part_and_still_finds_the_flying_pixels() -> None:
    xyz, flying = wall_frame()
    far = far_quartile(xyz, np.zeros(3))
    flat = denoise(xyz).keep
    ranged = denoise(xyz, sensor=np.zeros(3)).keep
    # one spacing for the whole frame: the sparse far quarter looks like noise
    assert (~flat[far & ~flying]).mean() > 0.9
    assert (~ranged[far & ~flying]).mean() < 0.01 and (~ranged[~flying]).mean() < 0.01
    assert (~ranged[flying]).mean() > 0.95


def test_the_angular_spacing_is_the_median_spacing_over_range() -> None:
    xyz, _ = wall_frame(outliers=0.0)
    angular = reference_spacing(xyz, sensor=np.zeros(3))
    assert angular == pytest.approx(np.median(nearest_distances(xyz, np.ones(len(xyz), bool), np.zeros(3))), rel=1e-12)
    assert 5e-3 < angular < 8e-3  # the pixel pitch, 6.3 mrad
    # a point at the sensor has no direction: left out, and it is noise (expected spacing 0)
    at_sensor = np.vstack([xyz, np.zeros(3)])
    assert reference_spacing(at_sensor, sensor=np.zeros(3)) == pytest.approx(angular, rel=1e-3)
    assert not denoise(at_sensor, sensor=np.zeros(3)).keep[-1]
    with pytest.raises(ValueError, match="sensor"):
        denoise(xyz, sensor=np.array([0.0, np.nan, 0.0]))


@settings(max_examples=8, deadline=None)
@given(st.sampled_from([(5e5, 5e6, 0.0), (-120.0, 3.0, 40.0)]), st.sampled_from([1e-3, 1.0, 1e3]),
       st.integers(0, 2**31))
def test_range_decisions_are_invariant_under_moving_the_frame_and_its_sensor(shift: tuple[float, float, float],
                                                                           scale: float, seed: int) -> None:
    xyz, _ = wall_frame(seed=1)
    turn = Rotation.random(random_state=seed).as_matrix()
    base = denoise(xyz, sensor=np.zeros(3)).keep
    moved = denoise((xyz @ turn.T) * scale + shift, sensor=np.asarray(shift)).keep
    assert (base == moved).mean() >= 0.999


def test_the_sensor_option_parses_to_auto_none_or_a_position() -> None:
    assert parse_sensor_origin("auto") == "auto" and parse_sensor_origin(" None ") == "none"
    assert parse_sensor_origin("1, -2.5, 3e2") == (1.0, -2.5, 300.0)
    assert RunOptions(sensor_origin=[1, 2, 3]).sensor_origin == "1.0,2.0,3.0"  # a TOML list
    for bad in ("1,2", "a,b,c", "nan,0,0", "1,2,inf", True, [1, 2]):
        with pytest.raises(InputError, match="sensor_origin"):
            parse_sensor_origin(bad)
        with pytest.raises(InputError, match="sensor_origin"):
            RunOptions(sensor_origin=bad)  # type: ignore[arg-type]


def test_auto_takes_the_viewpoint_of_organised_frames_only(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    xyz, _ = wall_frame()
    one = write_frame(tmp_path / "one.pcd", xyz, (1.0, 2.0, 3.0))
    two = write_frame(tmp_path / "two.pcd", xyz, (0.0, 0.0, 0.0))
    flat = write_frame(tmp_path / "flat.pcd", xyz, (1.0, 2.0, 3.0), height=1)  # unorganised: no single frame
    headers = {p: survey([str(p)]).headers[0] for p in (one, two, flat)}
    assert resolve_sensor("auto", [str(one)], [headers[one]]) == (1.0, 2.0, 3.0)
    assert resolve_sensor("auto", [str(flat)], [headers[flat]]) is None
    assert resolve_sensor("none", [str(one)], [headers[one]]) is None
    assert resolve_sensor("4,5,6", [str(flat)], [headers[flat]]) == (4.0, 5.0, 6.0)
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        assert resolve_sensor("auto", [str(one), str(two)], [headers[one], headers[two]]) is None
    assert "one viewpoint" in caplog.text
    assert describe(one)["sensor"] == [1.0, 2.0, 3.0] and describe(flat)["sensor"] is None
    assert "organised 160 x 120, sensor at (1, 2, 3)" in format_description(describe(one))
    assert "sensor" not in format_description(describe(flat))


def test_the_halo_allows_for_the_spacing_of_the_farthest_point(tmp_path: Path) -> None:
    xyz, _ = wall_frame()
    path = write_frame(tmp_path / "f.pcd", xyz, (0.0, 0.0, 0.0))
    sv, tpdn = survey([str(path)]), [get_stage("tpdn")]
    ranged = make_plan(sv, tpdn, RunOptions(stages=("tpdn",), memory="2GiB"), cores=2)
    flat = make_plan(sv, tpdn, RunOptions(stages=("tpdn",), memory="2GiB", sensor_origin="none"), cores=2)
    assert ranged.sensor == (0.0, 0.0, 0.0) and flat.sensor is None and flat.reach == 1.0
    assert ranged.reach > 1.5 and ranged.halo == pytest.approx(flat.halo * ranged.reach, rel=1e-12)
    assert "sensor at (0, 0, 0)" in ranged.describe()
    assert range_reach((0.0, 0.0, 0.0), np.array([[0.0, 0.0, 1.0]]), (0, 0, 0), (0, 0, 4)) == 4.0
    assert range_reach(None, np.array([[0.0, 0.0, 1.0]]), (0, 0, 0), (0, 0, 4)) == 1.0


@pytest.mark.parametrize("viewpoint", [(0.0, 0.0, 0.0), (350.0, -20.0, 12.5)])
def test_tiled_frames_equal_the_untiled_range_decisions(tmp_path: Path, viewpoint: tuple[float, float, float]) -> None:
    xyz, _ = wall_frame()
    path = write_frame(tmp_path / "f.pcd", xyz + viewpoint, viewpoint)
    points = read(path)[0].xyz
    report = run(path, tmp_path / "o.pcd", stages=("tpdn",), tile_points=2_500, scheduler="sync", memory="2GiB",
                 quiet=True, scores=str(tmp_path / "s.npy"))
    assert report["tiles"]["tasks"] >= 8 and report["sensor"] == list(viewpoint)
    assert report["angular_spacing"] == pytest.approx(reference_spacing(points, sensor=np.asarray(viewpoint)),
                                                      rel=1e-9)
    rec = np.load(tmp_path / "s.npy")
    tiled = np.empty(len(points))
    tiled[rec["index"]] = rec["score"]
    untiled = denoise(points, sensor=np.asarray(viewpoint)).keep
    agree = (tiled < 0.5) == untiled
    assert agree.mean() >= 0.999, agree.mean()
    far = far_quartile(points, np.asarray(viewpoint))
    assert (tiled[far] >= 0.5).mean() < 0.03


def test_sensor_origin_none_and_a_given_position_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    xyz, _ = wall_frame()
    organised = write_frame(tmp_path / "f.pcd", xyz, (0.0, 0.0, 0.0))
    unorganised = write_frame(tmp_path / "u.pcd", xyz, (0.0, 0.0, 0.0), height=1)
    points = read(organised)[0].xyz
    far = far_quartile(points, np.zeros(3))
    removed = {}
    for name, src, extra in (("auto", organised, []), ("none", organised, ["--sensor-origin", "none"]),
                             ("given", unorganised, ["--sensor-origin", "0,0,0"])):
        out = tmp_path / f"{name}.npy"
        assert main(["denoise", str(src), "-o", str(tmp_path / f"{name}.pcd"), "--quiet", "--scores", str(out),
                     *extra]) == 0
        rec = np.load(out)
        noise = np.zeros(len(points), bool)
        noise[rec["index"]] = rec["score"] >= 0.5
        removed[name] = noise[far].mean()
    assert removed["auto"] < 0.03 and removed["given"] < 0.03 and removed["none"] > 0.5, removed
    assert main(["denoise", str(organised), "-o", str(tmp_path / "x.pcd"), "--sensor-origin", "1,2"]) == 2
    assert "sensor_origin" in capsys.readouterr().err
    assert not (tmp_path / "x.pcd").exists()


def test_the_table_scene_keeps_its_far_table(tmp_path: Path) -> None:
    if not TABLE.exists():
        pytest.skip(f"shared test data missing: {TABLE}")
    points, header = read(TABLE, drop_nan=True)
    viewpoint = np.asarray(header.meta["viewpoint"][:3], dtype=np.float64)
    far = far_quartile(points.xyz, viewpoint)
    report = run(TABLE, tmp_path / "o.pcd", stages=("tpdn",), drop_invalid=True, quiet=True, memory="2GiB",
                 scores=str(tmp_path / "s.npy"))
    assert report["sensor"] == viewpoint.tolist()
    rec = np.load(tmp_path / "s.npy")
    noise = np.zeros(len(points.xyz), bool)
    noise[rec["index"]] = rec["score"] >= 0.5
    # one spacing for the frame removed 98.7 % of this quartile (benchmarks/denoise_real.py)
    assert noise[far].mean() < 0.05 and noise.mean() < 0.03, (noise[far].mean(), noise.mean())


def test_a_denoised_frame_stays_a_sensor_frame(tmp_path: Path) -> None:
    xyz, _ = wall_frame()
    frame = write_frame(tmp_path / "f.pcd", xyz + (5.0, 0.0, 0.0), (5.0, 0.0, 0.0))
    once = run(frame, tmp_path / "once.pcd", stages=("tpdn",), quiet=True, memory="2GiB")
    header = read(tmp_path / "once.pcd")[1]
    assert once["output_points"] < len(xyz) and header.meta["height"] == 1  # no longer a grid
    assert frame_origin(header) == (5.0, 0.0, 0.0)
    assert run(tmp_path / "once.pcd", tmp_path / "twice.pcd", stages=("tpdn",), quiet=True,
               memory="2GiB")["sensor"] == [5.0, 0.0, 0.0]
    unorganised = write_frame(tmp_path / "u.pcd", xyz, (5.0, 0.0, 0.0), height=1)
    run(unorganised, tmp_path / "u_out.pcd", stages=("tpdn",), quiet=True, memory="2GiB")
    assert frame_origin(read(tmp_path / "u_out.pcd")[1]) is None
    assert b"pcstream_sensor_frame" not in (tmp_path / "u_out.pcd").read_bytes()[:400]


def test_a_resumed_frame_reuses_its_angular_spacing(tmp_path: Path) -> None:
    import zarr

    xyz, _ = wall_frame()
    frame = write_frame(tmp_path / "f.pcd", xyz, (0.0, 0.0, 0.0))
    store = tmp_path / "tiles"
    first = run(frame, tmp_path / "a.pcd", stages=("tpdn",), quiet=True, memory="2GiB", tile_points=5_000,
                tile_store=str(store), keep_tiles=True)
    assert zarr.open_group(str(store), mode="r").attrs["angular_spacing"] == first["angular_spacing"]
    again = run(frame, tmp_path / "b.pcd", stages=("tpdn",), quiet=True, memory="2GiB", tile_points=5_000,
                tile_store=str(store))
    assert again["tiles"]["resumed"] == again["tiles"]["tasks"] and again["angular_spacing"] == first["angular_spacing"]
    assert (tmp_path / "a.pcd").read_bytes() == (tmp_path / "b.pcd").read_bytes()
    tile_scope = run(frame, tmp_path / "c.pcd", stages=("tpdn",), quiet=True, memory="2GiB", tile_points=5_000,
                     threshold_scope="tile")
    assert tile_scope["angular_spacing"] == first["angular_spacing"]
