"""`pcstream eval`: the same numbers as the API, on files, with every key of the contract."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pcstream.cli import main
from pcstream.evaluation import METRIC_KEYS, evaluate
from pcstream.io import CloudHeader, PointChunk, read, write
from pcstream.meshio import load_mesh, save_mesh
from pcstream.synth import make_case


@pytest.fixture
def camel_case(shared, tmp_path: Path) -> tuple[Path, Path, Path]:
    case = make_case(load_mesh(shared("meshes", "pugan-test", "camel.off")), n_input=512, n_gt=2048,
                     sigma=0.01, input_method="random", seed=3)
    pred, gt, mesh = tmp_path / "pred.npy", tmp_path / "gt.ply", tmp_path / "camel.ply"
    np.save(pred, case.input_points)
    save_mesh(mesh, case.mesh)
    write(gt, PointChunk(case.gt_points), like=CloudHeader(format="npy", count=len(case.gt_points)))
    return pred, gt, mesh


def test_eval_json_equals_api(capsys: pytest.CaptureFixture[str], camel_case: tuple[Path, Path, Path]) -> None:
    pred, gt, mesh = camel_case
    assert main(["eval", str(pred), "--gt-points", str(gt), "--gt-mesh", str(mesh), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == set(METRIC_KEYS) == {"cd", "cd_l1", "hd", "emd", "p2f_mean", "p2f_p95", "vnnd",
                                                "nnd_cv", "n_pred", "n_gt"}
    assert printed == evaluate(pred, gt, mesh)


def test_eval_without_mesh_nulls_mesh_keys(capsys: pytest.CaptureFixture[str], camel_case: tuple[Path, Path, Path]) -> None:
    pred, gt, _ = camel_case
    assert main(["eval", str(pred), "--gt-points", str(gt), "--json", "--resample", "256"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["p2f_mean"] is None and printed["p2f_p95"] is None and printed["n_pred"] == 256


def test_eval_per_point(capsys: pytest.CaptureFixture[str], camel_case: tuple[Path, Path, Path], tmp_path: Path) -> None:
    pred, gt, mesh = camel_case
    out = tmp_path / "per_point.ply"
    assert main(["eval", str(pred), "--gt-mesh", str(mesh), "--per-point", str(out)]) == 0
    points, _ = read(out)
    assert np.array_equal(points.xyz, np.load(pred))
    assert points.attrs["gt_distance"].mean() == pytest.approx(evaluate(pred, gt_mesh=mesh)["p2f_mean"])


def test_eval_needs_ground_truth(capsys: pytest.CaptureFixture[str], camel_case: tuple[Path, Path, Path]) -> None:
    assert main(["eval", str(camel_case[0])]) == 2
    assert "gt-mesh" in capsys.readouterr().err


def test_eval_refuses_nan_points_naming_the_file_then_drops_them_on_request(
        capsys: pytest.CaptureFixture[str], camel_case: tuple[Path, Path, Path], tmp_path: Path) -> None:
    pred, gt, mesh = camel_case
    points = np.load(pred)
    holed = points.copy()
    holed[::7] = np.nan  # an organised scan's empty pixels
    nan_pred = tmp_path / "holed.npy"
    np.save(nan_pred, holed)
    assert main(["eval", str(nan_pred), "--gt-points", str(gt), "--json"]) == 2
    err = capsys.readouterr().err
    assert f"{nan_pred}: 74 of 512 points have NaN or infinite coordinates" in err and "--drop-invalid" in err
    per_point = tmp_path / "per_point.ply"
    assert main(["eval", str(nan_pred), "--gt-points", str(gt), "--gt-mesh", str(mesh), "--json", "--drop-invalid",
                 "--per-point", str(per_point)]) == 0
    kept = np.isfinite(holed).all(axis=1)
    assert json.loads(capsys.readouterr().out) == evaluate(points[kept], gt, mesh)
    written, _ = read(per_point)
    assert len(written) == int(kept.sum()) == 438
    with pytest.raises(ValueError, match="pred: 74 of 512 points have NaN"):  # an array: named by its role
        evaluate(holed, gt)
