"""`pcstream denoise`: --scores (NPY and Parquet), --explain DIR, --threshold-scope global|tile."""
from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest

import pcstream.engine
from pcstream.cli import main
from pcstream.engine import run
from pcstream.errors import InputError
from pcstream.testing import crop

LONE_STAR = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "lone-star.laz"
STRIP = (2.0, 0.25)  # about 2 100 points of lone-star.laz
COMMON = ["--scheduler", "sync", "--memory", "2GiB", "-q"]


@pytest.fixture(scope="module")
def strip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not LONE_STAR.exists():
        pytest.skip(f"shared test data missing: {LONE_STAR}")
    path = tmp_path_factory.mktemp("denoise") / "strip.las"
    crop(LONE_STAR, path, size=STRIP)
    return path


def test_scores_and_explanation_from_the_cli(tmp_path: Path, strip: Path) -> None:
    out, scores, explain = tmp_path / "out.las", tmp_path / "scores.npy", tmp_path / "why"
    assert main(["denoise", str(strip), "-o", str(out), "--tile-points", "300", "--scores", str(scores),
                 "--explain", str(explain), "--report", str(tmp_path / "r.json"), *COMMON]) == 0
    n = laspy.read(strip).header.point_count
    rec = np.load(scores)
    assert rec.dtype.names == ("source", "index", "score")
    assert sorted(rec["index"].tolist()) == list(range(n)) and (rec["source"] == 0).all()
    assert ((rec["score"] >= 0) & (rec["score"] <= 1)).all()
    result = laspy.read(out)
    assert result.header.point_count == int((rec["score"] < 0.5).sum())  # TPDn keeps score < 0.5
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["tiles"]["tasks"] >= 4 and report["scores"]["rows"] == n
    fits = json.loads((explain / "tpdn.json").read_text())
    assert set(fits) == {"angle", "size"} and (explain / "tpdn.png").stat().st_size > 0
    assert n // 2 < fits["size"]["samples"] <= n  # the merged histogram: each point once (fitted range)


def test_parquet_scores_equal_the_npy_ones(tmp_path: Path, strip: Path) -> None:
    import pyarrow.parquet as pq

    for name in ("s.npy", "s.parquet"):
        run(strip, tmp_path / "o.las", stages=("tpdn",), tile_points=300, scheduler="sync", memory="2GiB",
            quiet=True, scores=str(tmp_path / name))
    table = pq.read_table(tmp_path / "s.parquet")
    rec = np.load(tmp_path / "s.npy")
    assert table.column_names == ["source", "index", "score"]
    for name in rec.dtype.names:
        assert np.array_equal(table.column(name).to_numpy(), rec[name])


def _scores(src: Path, tmp: Path, scope: str, tile_points: int) -> np.ndarray:
    path = tmp / f"{scope}-{tile_points}.npy"
    run(src, tmp / "o.las", stages=("tpdn",), tile_points=tile_points, scheduler="sync", memory="2GiB",
        quiet=True, scores=str(path), threshold_scope=scope)
    rec = np.load(path)
    return rec["score"][np.argsort(rec["index"])]


def test_threshold_scope_tile_fits_each_tile_alone(tmp_path: Path, strip: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    # one tile: the merged statistic is that tile's own, so both scopes agree exactly
    assert np.array_equal(_scores(strip, tmp_path, "global", 10**5), _scores(strip, tmp_path, "tile", 10**5))
    global_scores = _scores(strip, tmp_path, "global", 300)

    def no_partial(*args: object) -> None:
        raise AssertionError("threshold_scope='tile' ran a global-statistic pass")

    monkeypatch.setattr(pcstream.engine, "partial_task", no_partial)
    tile_scores = _scores(strip, tmp_path, "tile", 300)
    assert not np.array_equal(global_scores, tile_scores)


def test_explain_needs_the_global_scope(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="explain"):
        run("x.las", tmp_path / "o.las", explain=str(tmp_path), threshold_scope="tile")
    with pytest.raises(InputError, match="scores"):
        run("x.las", tmp_path / "o.las", scores=str(tmp_path / "s.csv"))


def test_the_final_pass_reuses_the_partial_pass_analysis_and_changes_nothing(
        tmp_path: Path, strip: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pcstream.denoising.stage
    import pcstream.denoising.tpdn
    import pcstream.engine.tasks

    calls: list[int] = []
    analyse = pcstream.denoising.tpdn.analyse

    def counted(xyz: np.ndarray, **kwargs: object) -> object:
        calls.append(len(xyz))
        return analyse(xyz, **kwargs)

    monkeypatch.setattr(pcstream.denoising.stage, "analyse", counted)  # the partial pass
    monkeypatch.setattr(pcstream.denoising.tpdn, "analyse", counted)  # denoise, in the final pass

    def tpdn_run(name: str) -> tuple[dict, laspy.LasData, np.ndarray]:
        store = tmp_path / f"{name}.tiles"
        report = run(strip, tmp_path / f"{name}.las", stages=("tpdn",), tile_points=300, scheduler="sync",
                     memory="2GiB", quiet=True, scores=str(tmp_path / f"{name}.npy"), tile_store=str(store),
                     keep_tiles=True)
        assert not list((store / "carry").glob("*")), "a finished task leaves no carry behind"
        return report, laspy.read(tmp_path / f"{name}.las"), np.load(tmp_path / f"{name}.npy")

    carried, las, scores = tpdn_run("carried")
    tasks = carried["tiles"]["tasks"]
    timing = carried["stages"]["tpdn"]  # the partial pass, where the analysis runs, is counted
    assert 0 < timing["partial_seconds"] < timing["seconds"]
    assert tasks >= 4 and len(calls) == tasks  # one analysis per task: the partial pass's
    calls.clear()
    monkeypatch.setattr(pcstream.engine.tasks, "load_carry", lambda *args: None)
    fresh, las_fresh, scores_fresh = tpdn_run("fresh")
    assert len(calls) == 2 * tasks
    assert np.array_equal(scores, scores_fresh) and las.header.point_count < laspy.read(strip).header.point_count
    for dim in ("X", "Y", "Z", "intensity", "classification"):
        assert np.array_equal(las[dim], las_fresh[dim])


def test_a_carry_is_used_only_for_the_input_it_was_made_from(tmp_path: Path) -> None:
    from pcstream.engine.carry import drop_carries, input_digest, load_carry, save_carry
    from pcstream.engine.plan import TaskSpec

    xyz, core = np.random.default_rng(0).random((50, 3)), np.arange(50) < 30
    attrs = {"intensity": np.arange(50, dtype=np.uint16)}
    spec = TaskSpec(3, 0, 1)
    digest = input_digest(xyz, core, attrs)
    save_carry(tmp_path, spec, 0, digest, {"angle": xyz[:, 0]})
    assert np.array_equal(load_carry(tmp_path, spec, 0, digest)["angle"], xyz[:, 0])
    moved = xyz.copy()
    moved[7, 2] = np.nextafter(moved[7, 2], 2.0)  # one coordinate one ulp away
    for other in (input_digest(moved, core, attrs), input_digest(xyz, ~core, attrs),
                  input_digest(xyz, core, {"intensity": attrs["intensity"] + 1})):
        assert other != digest and load_carry(tmp_path, spec, 0, other) is None
    assert load_carry(tmp_path, TaskSpec(3, 1, 2), 0, digest) is None  # another task
    assert load_carry(tmp_path, spec, 1, digest) is None  # another stage
    drop_carries(tmp_path, spec)
    assert load_carry(tmp_path, spec, 0, digest) is None


def test_a_run_that_removes_every_point_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Open3D's SOR drops a point whose k nearest all coincide with it: a cloud of one repeated point goes
    src, out = tmp_path / "same.xyz", tmp_path / "out.xyz"
    np.savetxt(src, np.tile([5000.0, 7000.0, 100.0], (300, 1)), fmt="%.3f")
    assert main(["denoise", str(src), "-o", str(out), "--method", "sor", *COMMON]) == 0
    assert "every one of the 300 input points was judged noise (sor 300)" in capsys.readouterr().err
    assert out.read_text().splitlines() == ["x y z"]  # a valid file with its header and no rows


@pytest.mark.parametrize("method, flag, match", [
    ("radius", "--scores", "scores: no stage of this run \\(radius\\) gives per-point scores"),
    ("sor", "--explain", "explain: no stage of this run \\(sor\\) has fitted thresholds"),
])
def test_a_side_output_no_stage_can_give_is_refused_up_front(tmp_path: Path, strip: Path, method: str, flag: str,
                                                            match: str) -> None:
    # it used to write an empty scores file, or no explanation at all, without a word
    target = tmp_path / ("s.npy" if flag == "--scores" else "why")
    with pytest.raises(InputError, match=match):
        run(strip, tmp_path / "o.las", stages=(method,), scheduler="sync", memory="2GiB", quiet=True,
            **{flag.lstrip("-"): str(target)})
    assert not target.exists() and not (tmp_path / "o.las").exists()


def test_classes_that_select_no_point_pass_everything_through_with_a_warning(
        shared, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from pcstream.engine.carry import input_digest

    assert input_digest(np.zeros((0, 3)), np.zeros(0, bool), {"rgb": np.zeros((0, 3), np.uint16)})  # no rows: a digest
    src = shared("las", "fullwave.laz")  # every point is class 0: a TPDn tile task gets no row at all
    with caplog.at_level("WARNING", logger="pcstream"):
        report = run(src, tmp_path / "out.laz", stages=("tpdn",), classes=(2,), scheduler="sync", quiet=True)
    assert "none of the 10,750 input points is in classes 2" in caplog.text
    assert report["output_points"] == report["input_points"] == 10_750
    before, after = laspy.read(src), laspy.read(tmp_path / "out.laz")
    key = lambda las: np.sort(np.stack([las.X, las.Y, las.Z], axis=1).view("i4,i4,i4").ravel())  # noqa: E731
    assert np.array_equal(key(before), key(after))
