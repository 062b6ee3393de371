"""The engine with the identity stage: every input point out once, unchanged; plan; refusals."""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from pcstream.engine import RunOptions, run
from pcstream.engine import _check_request as check_request
from pcstream.engine.plan import survey
from pcstream.errors import InputError
from pcstream.stages import get_stage

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
# every shared LAS/LAZ file, fullwave.laz (point format 10, no .wdp beside it) included; the two
# largest are left to the slow run.
LARGE = {"las_with_several_extra_byte_bloc.laz", "lone-star.laz"}
LAS_FILES = sorted(p.name for p in DATA.joinpath("las").glob("*.la[sz]")) if DATA.exists() else []


def _sorted_records(path: Path) -> tuple[laspy.LasData, np.ndarray]:
    las = laspy.read(path)
    return las, np.lexsort([np.asarray(las[d]) for d in ("gps_time", "Z", "Y", "X") if d in las.point_format.dimension_names])


def assert_same_points(src: Path, out: Path) -> None:
    """Sorted raw X/Y/Z and every dimension equal; header fields that must round-trip equal."""
    a, ka = _sorted_records(src)
    b, kb = _sorted_records(out)
    assert len(a.points) == len(b.points)
    assert list(a.point_format.dimension_names) == list(b.point_format.dimension_names)
    for dim in a.point_format.dimension_names:
        assert np.array_equal(np.asarray(a[dim])[ka], np.asarray(b[dim])[kb]), dim
    ha, hb = a.header, b.header
    assert (ha.version, ha.point_format.id, ha.point_count) == (hb.version, hb.point_format.id, hb.point_count)
    assert np.array_equal(ha.scales, hb.scales) and np.array_equal(ha.offsets, hb.offsets)
    def vlrs(header: laspy.LasHeader) -> list[tuple[str, int]]:  # a COPC index does not describe the output
        return [(v.user_id, v.record_id) for v in header.vlrs if v.user_id != "copc"]

    assert vlrs(ha) == vlrs(hb)


def _count(path: Path) -> int:
    with laspy.open(path) as las:
        return int(las.header.point_count)


def _tile_points(path: Path) -> int:
    return max(50, _count(path) // 10)


def _identity(path: Path, out: Path, **kw: object) -> dict:
    options = dict(stages=("none",), scheduler="sync", tile_points=_tile_points(path), quiet=True)
    return run(path, out, **{**options, **kw})


@pytest.mark.parametrize("name", [n if n not in LARGE else pytest.param(n, marks=pytest.mark.slow) for n in LAS_FILES])
def test_identity_round_trips_every_las_file(tmp_path: Path, shared, name: str) -> None:
    src = shared("las", name)
    out = tmp_path / f"out{src.suffix}"
    report = _identity(src, out)
    assert report["tiles"]["tasks"] >= 8
    assert report["input_points"] == report["output_points"] == _count(src)
    assert_same_points(src, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # store removed, no partial file


def test_waveform_points_without_their_wdp_file_go_through_with_a_logged_warning(
        tmp_path: Path, shared, caplog: pytest.LogCaptureFixture) -> None:
    src = shared("las", "fullwave.laz")
    assert not src.with_suffix(".wdp").exists()
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        report = _identity(src, tmp_path / "out.laz")
    assert report["output_points"] == 10_750
    assert any("no .wdp file" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    assert_same_points(src, tmp_path / "out.laz")


def test_points_outside_the_header_bounds_are_kept(tmp_path: Path, shared) -> None:
    src = shared("las", "test1_4.las")
    las = laspy.read(src)
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    assert ((xyz < las.header.mins) | (xyz > las.header.maxs)).any()
    _identity(src, tmp_path / "out.las")
    assert_same_points(src, tmp_path / "out.las")


def test_two_runs_give_identical_bytes(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")
    _identity(src, tmp_path / "a.laz")
    _identity(src, tmp_path / "b.laz")
    assert (tmp_path / "a.laz").read_bytes() == (tmp_path / "b.laz").read_bytes()


def test_the_tile_store_is_kept_on_request_and_sorted_by_tile(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    _identity(src, tmp_path / "out.las", keep_tiles=True, tile_store=str(tmp_path / "store"))
    from pcstream.tiling.store import TileStore

    store = TileStore.open(tmp_path / "store")
    owned = sum(int((~store.load(t).halo).sum()) for t in range(store.grid.count))
    assert owned == 1065 and store.attrs["tiled"]
    header = store.attrs["headers"][0]
    assert header["count"] == 1065 and "pcstream_las" in header["meta"] and header["scale"] == [0.01, 0.01, 0.01]
    assert store.attrs["fingerprint"]["options"]["tile_points"] == _tile_points(src)


@pytest.mark.parametrize(("scheduler", "workers", "processes"), [
    ("sync", None, "memory of this process"), ("local", None, "on threads of its own"),
    ("local", 1, "memory per worker")])
def test_dry_run_prints_the_plan_and_writes_nothing(tmp_path: Path, shared, capsys: pytest.CaptureFixture,
                                                     scheduler: str, workers: int | None, processes: str) -> None:
    src = shared("las", "autzen_trim.laz")
    report = _identity(src, tmp_path / "out.laz", dry_run=True, scheduler=scheduler, workers=workers)
    text = capsys.readouterr().out
    for word in ("tiles:", "points per tile", "halo", "workers", processes, "memory total", "disk"):
        assert word in text
    assert report["dry_run"] and list(tmp_path.iterdir()) == []


def test_a_budget_too_small_is_refused_before_any_work(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    with pytest.raises(InputError, match="memory: 64MiB is too small"):
        run(src, tmp_path / "out.las", stages=("none",), memory="64MiB", quiet=True)
    assert list(tmp_path.iterdir()) == []


def test_plan_fits_the_budget_and_splits_dense_tiles(shared) -> None:
    from pcstream.engine.plan import make_plan

    sv = survey([str(shared("las", "autzen_trim.laz"))])
    stages = [get_stage("none")]
    small = make_plan(sv, stages, RunOptions(stages=("none",), memory="400MiB"), cores=2)
    large = make_plan(sv, stages, RunOptions(stages=("none",), memory="8GiB"), cores=2)
    for plan in (small, large):
        assert plan.est_total <= plan.budget
        assert plan.counts.sum() == 110_000
    assert small.counts.max() <= large.counts.max()
    with pytest.raises(InputError, match="tile_points"):
        make_plan(sv, stages, RunOptions(stages=("none",), memory="400MiB", tile_points=10**8), cores=2)


def test_identical_points_are_split_by_index(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import dataclasses

    import pcstream.stages
    from pcstream.engine.plan import make_plan
    from pcstream.io import CloudHeader, PointChunk, write

    # a stage this hungry leaves room for about 3k rows per task
    monkeypatch.setattr(pcstream.stages, "IDENTITY", dataclasses.replace(pcstream.stages.IDENTITY, bytes_per_point=3e4))
    path = tmp_path / "same.xyz"
    write(path, PointChunk(np.ones((12_000, 3))), CloudHeader(format="xyz", count=12_000))
    plan = make_plan(survey([str(path)]), [get_stage("none")],
                     RunOptions(stages=("none",), memory="300MiB", scheduler="sync"))
    assert plan.tasks[0].parts > 1 and len(plan.tasks) == plan.tasks[0].parts
    report = run(path, tmp_path / "out.xyz", stages=("none",), memory="300MiB", scheduler="sync", quiet=True)
    assert report["output_points"] == 12_000 and report["tiles"]["tasks"] == plan.tasks[0].parts


@pytest.mark.parametrize("bad, match", [
    (dict(stages=()), "stages"), (dict(stages=("nope",)), "stages"), (dict(memory="lots"), "memory"),
    (dict(workers=0), "workers"), (dict(workers=True), "workers"), (dict(tile_points=2.5e4), "tile_points"),
    (dict(chunk_points=True), "chunk_points"), (dict(retries=False), "retries"),
    (dict(sensor_origin="1,2"), "sensor_origin"), (dict(scheduler="udp://x"), "scheduler"), (dict(noise_action="burn"), "noise_action"),
    (dict(noise_action="remove"), "noise_action: expected one of drop, classify, withhold"),
    (dict(classes=(300,)), "classes"), (dict(dedup_tolerance=2.0), "dedup_tolerance"), (dict(colour="red"), "colour"),
    (dict(stages=("none",), stage_options={"tpdn": {}}), "stage_options"),
    (dict(stages=("sor",), stage_options={"sor": {"kk": 3}}), "sor has no option kk; its options: k, std_ratio"),
    (dict(stages=("punet",), stage_options={"punet": {"ration": 3.0}}), "punet has no option ration"),
    (dict(stages=("none",), stage_options={"none": {"k": 1}}), "its options: none"),
    # values, refused before any tiling (in a task they failed the run after it, leaving a tile store)
    (dict(stages=("punet",), stage_options={"punet": {"ratio": 0.5}}), "punet.ratio: expected a real number ≥ 1"),
    (dict(stages=("punet",), stage_options={"punet": {"ratio": float("nan")}}), "punet.ratio"),
    (dict(stages=("punet",), stage_options={"punet": {"refine": "maybe"}}), "punet.refine: expected true or false"),
    (dict(stages=("punet",), stage_options={"punet": {"spread": 1}}), "punet.spread: expected true or false"),
    (dict(stages=("punet",), stage_options={"punet": {"even": "yes"}}), "punet.even: expected true or false"),
    (dict(stages=("punet",), stage_options={"punet": {"seed": "abc"}}), "punet.seed"),
    (dict(stages=("punet",), stage_options={"punet": {"device": "tpu"}}), "punet.device"),
    (dict(stages=("punet",), stage_options={"punet": {"memory_mb": 0}}), "punet.memory_mb"),
    (dict(stages=("punet",), stage_options={"punet": {"weights": "/no/such.pt"}}), "punet.weights"),
    (dict(stages=("punet",), stage_options={"punet": {"target_count": 2.5}}), "punet.target_count"),
    (dict(stages=("punet",), stage_options={"punet": {"target_count": 5000, "ratio": 2}}), "not both"),
    (dict(stages=("punet",), stage_options={"punet": {"model": "pugan"}}), "unknown upsampler 'pugan'"),
    (dict(stages=("sor",), stage_options={"sor": {"k": 0}}), "sor.k"),
    (dict(stages=("sor",), stage_options={"sor": {"std_ratio": -1}}), "sor.std_ratio"),
    (dict(stages=("radius",), stage_options={"radius": {"min_points": 2.5}}), "radius.min_points"),
    (dict(stages=("radius",), stage_options={"radius": {"radius": 0}}), "radius.radius"),
    (dict(stages=("tpdn",), stage_options={"tpdn": {"degree": 7}}), "tpdn.degree: expected one of 4, 5, 6"),
    (dict(stages=("tpdn",), stage_options={"tpdn": {"thin": 1}}), "tpdn.thin"),
])
def test_bad_options_are_refused_naming_the_option(bad: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        RunOptions().with_overrides(**bad)


def test_good_stage_option_values_pass() -> None:
    RunOptions().with_overrides(stages=("tpdn", "punet"), stage_options={
        "tpdn": {"degree": 5, "thin": True},
        "punet": {"ratio": 2, "refine": False, "seed": 3, "device": "cuda:1", "memory_mb": 64.5, "model": "punet"}})
    RunOptions().with_overrides(stages=("sor",), stage_options={"sor": {"k": 30, "std_ratio": 1}})
    RunOptions().with_overrides(stages=("radius",), stage_options={"radius": {"radius": 2.5, "min_points": 4}})


def test_requests_the_input_cannot_meet_are_refused(shared, tmp_path: Path) -> None:
    sv = survey([str(shared("las", "simple.las"))])  # LAS 1.2, point format 3
    none = [get_stage("none")]
    with pytest.raises(InputError, match="high_noise"):
        check_request(sv, none, RunOptions(stages=("none",), noise_action="classify", high_noise=True), tmp_path / "o.las")
    big = type(sv)(sv.paths, sv.headers, 2**32, sv.lo, sv.hi, sv.spacing)
    with pytest.raises(InputError, match="las_version='1.4'"):
        check_request(big, none, RunOptions(stages=("none",)), tmp_path / "o.las")
    check_request(big, none, RunOptions(stages=("none",), las_version="1.4"), tmp_path / "o.las")
    xyz = tmp_path / "p.xyz"
    xyz.write_text("0 0 0\n1 1 1\n")
    with pytest.raises(InputError, match="classification"):
        check_request(survey([str(xyz)]), none, RunOptions(stages=("none",), noise_action="classify"), tmp_path / "o.xyz")


def test_every_option_is_declared_with_help_and_flag() -> None:
    from pcstream.engine.options import option_fields

    for f in option_fields():
        assert f.metadata["help"] and f.metadata["flag"].startswith("--") and "fingerprint" in f.metadata


def test_geometric_stages_refuse_geographic_coordinates(shared, tmp_path: Path) -> None:
    src = shared("las", "epsg_4326.las")
    with pytest.raises(InputError, match="geographic"):
        run(src, tmp_path / "out.las", stages=("sor",), scheduler="sync", quiet=True)
    assert not (tmp_path / "out.las").exists()
    run(src, tmp_path / "same.las", stages=("none",), scheduler="sync", quiet=True)  # identity needs no metres
    assert (tmp_path / "same.las").exists()


def test_clouds_without_a_crs_field_are_metric_but_las_without_a_crs_is_not(shared, tmp_path: Path) -> None:
    # PCD (PCL's, no CRS) in a sensor frame's metres: coordinates within ±180 / ±90 are fine
    bun = shared("scans", "bun0.pcd")
    report = run(bun, tmp_path / "bun.ply", stages=("sor",), scheduler="sync", quiet=True)
    assert report["input_points"] == 397 and 300 < report["output_points"] < 397
    # a LAS file declares its CRS: without one, the same coordinates are taken for degrees
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.header.scales, las.header.offsets = [0.001] * 3, [0.0] * 3
    las.x, las.y, las.z = (np.linspace(0, 1, 50) for _ in range(3))
    las.write(tmp_path / "small.las")
    with pytest.raises(InputError, match="small.las: coordinates look geographic.*--assume-metric"):
        run(tmp_path / "small.las", tmp_path / "o.las", stages=("sor",), scheduler="sync", quiet=True)
    # unless the user says they are metres in a local frame
    assert run(tmp_path / "small.las", tmp_path / "o.las", stages=("sor",), assume_metric=True, scheduler="sync",
               quiet=True)["input_points"] == 50
    # pcstream's own CRS comment in a PLY counts: EPSG 4326 carried over from the LAS is refused
    from pcstream.convert import convert

    convert(shared("las", "epsg_4326.las"), tmp_path / "deg.ply")
    with pytest.raises(InputError, match="deg.ply: coordinates look geographic"):
        run(tmp_path / "deg.ply", tmp_path / "o.ply", stages=("sor",), scheduler="sync", quiet=True)


def test_nan_points_are_refused_naming_the_file_then_left_out_on_request(shared, tmp_path: Path) -> None:
    from pcstream.io import read

    src = shared("scans", "table_scene_mug_stereo_textured.pcd")
    with pytest.raises(InputError, match=r"table_scene_mug_stereo_textured.pcd: at least [\d,]+ points have NaN or "
                                         r"infinite coordinates.*--drop-invalid"):
        run(src, tmp_path / "out.pcd", stages=("none",), scheduler="sync", quiet=True)
    assert not list(tmp_path.iterdir())
    report = run(src, tmp_path / "out.pcd", stages=("none",), drop_invalid=True, scheduler="sync", quiet=True)
    chunk, _ = read(src)
    finite = np.isfinite(chunk.xyz).all(axis=1)
    assert report["dropped_invalid"] == int((~finite).sum()) > 0
    assert report["input_points"] == report["output_points"] == int(finite.sum())
    out, _ = read(tmp_path / "out.pcd")  # the identity: exactly the finite points, bit for bit (tile order)
    for got, want in zip(np.unique(out.xyz, axis=0, return_counts=True),
                         np.unique(chunk.xyz[finite], axis=0, return_counts=True)):
        assert np.array_equal(got, want)


@pytest.mark.parametrize("target", ["output", "dot", "link", "split", "report"])
def test_a_run_never_writes_over_one_of_its_inputs(shared, tmp_path: Path, target: str) -> None:
    src = tmp_path / "in" / "scan.las"
    src.parent.mkdir()
    src.write_bytes(shared("las", "simple.las").read_bytes())
    before = src.read_bytes()
    if target == "link":  # another name of the same file
        os.link(src, tmp_path / "scan.las")
    dst, extra = {"output": (src, {}), "dot": (src.parent / "." / "scan.las", {}), "link": (tmp_path / "scan.las", {}),
                  "split": (src.parent, {"split_by_source": True}),
                  "report": (tmp_path / "o.las", {"report": str(src)})}[target]
    with pytest.raises(InputError, match="scan.las: is one of the inputs"):
        run(src, dst, stages=("sor",), scheduler="sync", quiet=True, **extra)
    assert src.read_bytes() == before and sorted(p.name for p in src.parent.iterdir()) == ["scan.las"]


def test_plan_does_not_shatter_a_small_dense_cloud() -> None:
    """When no grid fits the budget, the plan takes the least halo-bound one, not the finest.

    The bundled example at 1 GiB with the default stages once planned 1 104 tiles of median
    4 points each (+4 025 % halo).
    """
    from pcstream.engine.plan import make_plan

    example = Path(__file__).resolve().parents[1] / "examples" / "data" / "part_scan.laz"
    options = RunOptions(memory="1GiB", stages=("tpdn", "punet"))
    plan = make_plan(survey([str(example)]), [get_stage(s) for s in options.stages], options)
    assert len(plan.tasks) < 500


@pytest.mark.parametrize(("workers", "cluster"), [(None, []), (1, ["cluster start"])])
def test_the_report_times_every_phase_and_pass_in_order(tmp_path: Path, shared, workers: int | None,
                                                       cluster: list[str]) -> None:
    src = shared("las", "simple.las")
    start = time.perf_counter()
    report = run(src, tmp_path / "out.las", stages=("radius", "sor"), workers=workers, quiet=True)
    wall = time.perf_counter() - start
    passes = ["spacing", "sor statistic", "tiles"]
    assert list(report["seconds"]) == ["survey", "planning", "tiling", *cluster, *passes,
                                       *(["cluster stop"] if cluster else []), "stitching"]
    assert all(s >= 0 for s in report["seconds"].values()) and sum(report["seconds"].values()) <= wall
    assert list(report["peak_rss_bytes"]["client_by_phase"]) == list(report["seconds"])
