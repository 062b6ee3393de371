"""pcstream.evaluate: the result dict, file inputs, per-point distances, the table."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from pcstream.errors import InputError
from pcstream.evaluation import METRIC_KEYS, evaluate, format_table, per_point_distances
from pcstream.meshio import load_mesh, normalize_mesh, save_mesh
from pcstream.metrics import cd, cd_l1, emd, fps, hd, nn_distances, nnd_cv, p2f, p2f_distances, vnnd
from pcstream.parts import procedural_part
from pcstream.synth import add_noise, poisson_disk, random_surface

MESH = procedural_part("stack", 2)
GT = poisson_disk(MESH, 1024, seed=0)
PRED = add_noise(random_surface(MESH, 600, seed=1), 0.01, seed=2).noisy


def test_all_metrics_match_direct_calls() -> None:
    result = evaluate(PRED, GT, MESH)
    assert tuple(result) == METRIC_KEYS
    face = p2f(PRED, MESH)
    expected = {"cd": cd(PRED, GT), "cd_l1": cd_l1(PRED, GT), "hd": hd(PRED, GT), "emd": emd(PRED, GT).value,
                "p2f_mean": face.mean, "p2f_p95": face.p95, "vnnd": vnnd(PRED), "nnd_cv": nnd_cv(PRED),
                "n_pred": 600, "n_gt": 1024}
    assert result == expected


def test_absent_inputs_give_none() -> None:
    only_points = evaluate(PRED, GT)
    assert only_points["p2f_mean"] is None and only_points["p2f_p95"] is None and only_points["cd"] is not None
    only_mesh = evaluate(PRED, gt_mesh=MESH)
    assert [k for k, v in only_mesh.items() if v is None] == ["cd", "cd_l1", "hd", "emd", "n_gt"]
    alone = evaluate(PRED)
    assert [k for k, v in alone.items() if v is not None] == ["vnnd", "nnd_cv", "n_pred"]
    single = evaluate(PRED[:1], GT)
    assert single["vnnd"] is None and single["nnd_cv"] is None and single["cd"] == cd(PRED[:1], GT)


def test_resample_uses_fps() -> None:
    result = evaluate(PRED, GT, resample=256)
    subset = PRED[fps(PRED, 256)]
    assert result["n_pred"] == 256 and result["cd"] == cd(subset, GT) and result["vnnd"] == vnnd(subset)
    for bad in (0, 601):
        with pytest.raises(ValueError, match="^resample"):
            evaluate(PRED, GT, resample=bad)


def test_quality_ordering() -> None:
    """A cleaner prediction scores better on every distance."""
    clean = evaluate(poisson_disk(MESH, 1024, seed=5), GT, MESH)
    noisy = evaluate(PRED, GT, MESH)
    for key in ("cd", "cd_l1", "hd", "emd", "p2f_mean", "p2f_p95"):
        assert clean[key] < noisy[key], key
    assert clean["p2f_p95"] < 1e-4


@pytest.mark.skipif(importlib.util.find_spec("pcstream.io.npy") is None, reason="pcstream.io.npy reader not written yet")
def test_file_inputs(tmp_path: Path) -> None:
    np.save(tmp_path / "pred.npy", PRED)
    np.save(tmp_path / "gt.npy", GT)
    save_mesh(tmp_path / "mesh.ply", MESH)
    from_files = evaluate(tmp_path / "pred.npy", str(tmp_path / "gt.npy"), tmp_path / "mesh.ply")
    assert from_files == evaluate(PRED, GT, MESH)
    assert np.array_equal(per_point_distances(tmp_path / "pred.npy", gt_mesh=tmp_path / "mesh.ply"),
                          p2f_distances(PRED, MESH))
    with pytest.raises(InputError, match="missing.npy: no such file"):
        evaluate(tmp_path / "missing.npy", GT)


def test_mesh_file_input(tmp_path: Path) -> None:
    save_mesh(tmp_path / "mesh.off", MESH)
    assert evaluate(PRED, gt_mesh=tmp_path / "mesh.off")["p2f_mean"] == pytest.approx(p2f(PRED, MESH).mean, rel=1e-5)
    with pytest.raises(InputError, match="no such file"):
        evaluate(PRED, gt_mesh=tmp_path / "nothing.off")


def test_per_point_distances() -> None:
    assert np.array_equal(per_point_distances(PRED, GT, MESH), p2f_distances(PRED, MESH))
    assert np.array_equal(per_point_distances(PRED, GT), nn_distances(PRED, GT))
    with pytest.raises(ValueError, match="^gt_points"):
        per_point_distances(PRED)


def test_format_table() -> None:
    result = dict(evaluate(PRED, GT), cd=0.000123456, n_pred=600)
    lines = format_table(result).splitlines()
    assert len(lines) == 1 + len(METRIC_KEYS)
    assert lines[0].split() == ["metric", "value", "x", "1e-3", "definition"]
    rows = {line.split()[0]: line.split() for line in lines[1:]}
    assert list(rows) == list(METRIC_KEYS)
    assert rows["cd"][1:3] == ["1.2346e-04", "0.1235"]
    assert rows["p2f_mean"][1] == "n/a" and rows["n_pred"][1] == "600"
    assert rows["nnd_cv"][1] == f"{result['nnd_cv']:.4f}"
    value_ends = {line.index(words[1], len(words[0])) + len(words[1]) for line, words in zip(lines[1:], rows.values())}
    assert len(value_ends) == 1  # the value column is right-aligned
    with pytest.raises(ValueError, match="^result"):
        format_table({"cd": 1.0})


def test_camel_protocol(shared) -> None:  # type: ignore[no-untyped-def]
    mesh = normalize_mesh(load_mesh(shared("meshes", "pugan-test", "camel.off"))).mesh
    gt = poisson_disk(mesh, 2048, seed=0)
    perfect = evaluate(gt, gt, mesh)
    assert perfect["cd"] == perfect["hd"] == perfect["emd"] == 0 and perfect["p2f_p95"] < 1e-5
    noisy = evaluate(add_noise(gt, 0.01, mode="absolute", seed=1).noisy, gt, mesh)
    # N(0, 0.01^2 I) offsets: mean |offset| = 0.01 * sqrt(8 / pi); the surface only sees the normal part
    assert 0.005 < noisy["p2f_mean"] < 0.01 * np.sqrt(8 / np.pi)


@pytest.mark.parametrize("call, name", [
    (lambda: evaluate(np.zeros((3, 2)), GT), "pred"),
    (lambda: evaluate(PRED, np.zeros((0, 3))), "gt_points"),
    (lambda: evaluate(PRED, gt_mesh=np.zeros((3, 3))), "gt_mesh"),
])
def test_bad_inputs(call, name: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=f"^{name}"):
        call()
