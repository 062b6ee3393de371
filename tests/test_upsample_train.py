"""Losses against hand-computed cases, training data, a tiny resumable run, the leak test."""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcstream.upsampling.data import cut_patches, random_rotations, sample_batch
from pcstream.upsampling.losses import chamfer, emd, repulsion
from pcstream.upsampling.model import PUNet
from pcstream.errors import InputError
from pcstream.upsampling.train import learning_rate, load_config, train, train_main

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def t(a: list) -> torch.Tensor:
    return torch.tensor(a, dtype=torch.float64).unsqueeze(0)


def test_chamfer_hand_computed():
    pred = t([[0, 0, 0], [1, 0, 0]])
    gt = t([[0, 0, 0], [0, 2, 0], [1, 1, 0]])
    # pred→gt: 0, 1 (mean 0.5); gt→pred: 0, 4, 1 (mean 5/3)
    assert float(chamfer(pred, gt)) == pytest.approx(0.5 + 5 / 3)


def test_emd_hand_computed_and_gradient_through_matched_pairs_only():
    pred = t([[0, 0, 0], [1, 0, 0]]).requires_grad_(True)
    gt = t([[1, 0.1, 0], [0, 0.1, 0]])
    loss = emd(pred, gt)
    assert float(loss.detach()) == pytest.approx(0.01)
    loss.backward()
    # d/dp mean_i |p_i − g_π(i)|² = 2 (p_i − g_π(i)) / M, with π the swap
    np.testing.assert_allclose(pred.grad[0].numpy(), [[0, -0.1, 0], [0, -0.1, 0]], atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_emd_matches_brute_force_over_all_bijections(seed):
    rng = np.random.default_rng(seed)
    p, g = rng.random((6, 3)), rng.random((6, 3))
    best = min(itertools.permutations(range(6)), key=lambda perm: sum(np.linalg.norm(p - g[list(perm)], axis=1)))
    want = np.mean(np.sum((p - g[list(best)]) ** 2, axis=1))
    assert float(emd(t(p.tolist()), t(g.tolist()))) == pytest.approx(want)


def test_emd_in_a_process_pool_equals_serial():
    rng = np.random.default_rng(0)
    p, g = torch.from_numpy(rng.random((4, 40, 3))), torch.from_numpy(rng.random((4, 40, 3)))
    assert float(emd(p, g, workers=2)) == float(emd(p, g, workers=1))


def test_repulsion_hand_computed_pair():
    pred = t([[0, 0, 0], [0.03, 0, 0]])
    assert float(repulsion(pred, k=2)) == pytest.approx(0.07 - 0.03 * math.exp(-1.0))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_repulsion_matches_a_loop(seed):
    p = np.random.default_rng(seed).random((12, 3)) * 0.1
    terms = []
    for i in range(12):
        d = np.sort(np.linalg.norm(p - p[i], axis=1))[1:5]
        terms += [0.07 - x * np.exp(-(x**2) / 0.03**2) for x in d]
    assert float(repulsion(t(p.tolist()))) == pytest.approx(np.mean(terms), rel=1e-9)


def test_cut_patches_are_normalised_knn_patches():
    pts = np.random.default_rng(0).random((3000, 3))
    patches = cut_patches(pts, 5, size=1024, seed=1)
    assert patches.shape == (5, 1024, 3) and patches.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(patches, axis=2).max(1), 1.0, rtol=1e-6)
    with pytest.raises(ValueError, match="points"):
        cut_patches(pts[:100], 1, size=1024)


def test_sample_batch_input_is_a_subset_of_the_target():
    gt = cut_patches(np.random.default_rng(1).random((2000, 3)), 3, size=1024)
    rng = np.random.default_rng(0)
    x, y = sample_batch(gt, rng, batch=4, jitter=0.0)
    assert x.shape == (4, 256, 3) and y.shape == (4, 1024, 3)
    for b in range(4):
        d, _ = cKDTree(y[b].numpy()).query(x[b].numpy())
        assert d.max() < 1e-6 and len(np.unique(x[b].numpy(), axis=0)) == 256
    r = random_rotations(50, rng)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)


def test_a_few_steps_reduce_the_loss():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    gt = cut_patches(np.random.default_rng(2).normal(size=(4000, 3)) * [1, 1, 0.05], 2, size=256)
    x, y = sample_batch(gt, rng, batch=2, input_size=64, augment=False)
    model = PUNet(4)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(10):
        pred = model(x)
        loss = chamfer(pred, y) + 0.01 * repulsion(pred)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    # The residual head starts at the input's own loss, so the first steps refine it.
    assert losses[-1] < 0.85 * losses[0]


def test_learning_rate_steps_down():
    cfg = {"lr": 1e-3, "decay": 0.7, "decay_every": 500}
    assert [learning_rate(s, cfg) for s in (0, 499, 500, 1000)] == pytest.approx([1e-3, 1e-3, 7e-4, 4.9e-4])


def tiny_config(tmp_path: Path, steps: int) -> Path:
    text = (ROOT / "configs" / "train_punet.toml").read_text()
    cfg = tmp_path / "tiny.toml"
    replace = {"steps": steps, "warmup_steps": 2, "batch": 2, "emd_batch": 1, "val_every": 2, "val_patches": 2,
               "parts": 2, "val_parts": 1, "part_patches": 3, "part_densities": "[2048]", "checkpoint_minutes": 0,
               "out_dir": '"out"', "log_csv": '"loss.csv"', "weights_dir": '"weights"'}
    lines = []
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        if key in ("meshes", "las"):
            line = f"{key} = []"
        elif key in replace:
            line = f"{key} = {replace[key]}"
        lines.append(line)
    cfg.write_text("\n".join(line for line in lines if not line.startswith(("  \"", "]"))) + "\n")
    return cfg


@pytest.mark.parametrize("edit, match", [
    (("steps = 3", "stepz = 3"), r"\[train\] has no key 'stepz'; its keys: model, ratio"),
    (("steps = 3", "steps = -3"), r"\[train\] steps: expected a whole number \(at least 0\), got -3"),
    (("lr = 1e-3", 'lr = "fast"'), r"\[train\] lr: expected a number"),
    (("parts = 2", ""), r"\[data\] parts is missing"),
    (("[data]", "[dataset]"), r"unknown section \[dataset\]"),
    (("part_densities = [2048]", "part_densities = 2048"), r"part_densities: expected a list of whole numbers"),
])
def test_a_bad_training_config_is_refused_naming_the_file_and_the_key(tmp_path, edit, match):
    cfg = tiny_config(tmp_path, 3)
    text = cfg.read_text()
    assert edit[0] in text
    cfg.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(InputError, match=match) as info:
        load_config(cfg)
    assert str(info.value).startswith(f"{cfg}: ")


def test_pcstream_train_on_a_bad_config_exits_2_with_one_line(tmp_path, capsys):
    from pcstream.cli import main

    cfg = tiny_config(tmp_path, 3)
    cfg.write_text(cfg.read_text().replace("steps = 3", "stepz = 3", 1))
    assert main(["train", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no key 'stepz'" in err[0]


def test_tiny_training_run_resumes_and_exports(tmp_path):
    cfg = tiny_config(tmp_path, 3)
    train(load_config(cfg))
    rows = (tmp_path / "loss.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[3].split(",")[4] == "emd" and (tmp_path / "loss.png").exists()
    train_main(str(tiny_config(tmp_path, 4)))
    rows = (tmp_path / "loss.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]
    state = torch.load(tmp_path / "weights" / "punet_x4.pt", weights_only=True)
    assert sum(v.numel() for v in state.values()) == 814_307
    assert all(v.dtype == torch.float32 for v in state.values())
    card = json.loads((tmp_path / "weights" / "punet_x4.json").read_text())
    assert card["steps"] == 4 and card["validation_cd"]["step"] == 4 and card["data"]["parts"] == 2


# --- train/test leak: no training mesh may be a PU-GAN test mesh (up to the 48 signed permutations)

SIGNED_PERMUTATIONS = [np.eye(3)[list(perm)] * signs for perm in itertools.permutations(range(3))
                       for signs in itertools.product((1, -1), repeat=3)]
LEAK_CD = 1e-3
SAMPLES = 10_000  # reference points per mesh: two samplings of one mesh read CD ≈ 2·area/(π·n) ≈ 4e-4
QUERIES = 2_000  # of them, the ones whose nearest distances are averaged


def unit_samples(mesh, seed: int) -> np.ndarray:
    from pcstream.synth import normalize_mesh, random_surface

    return random_surface(normalize_mesh(mesh).mesh, SAMPLES, seed=seed)


class Samples:
    """A sampled unit-sphere mesh: reference points, their tree, and the same for the
    quotient by signed permutations (p ↦ sort(|p|))."""

    def __init__(self, points: np.ndarray) -> None:
        self.points, self.tree = points, cKDTree(points)
        self.folded = np.sort(np.abs(points), axis=1)
        self.folded_tree = cKDTree(self.folded)


def cd_est(forward_queries: np.ndarray, forward_tree: cKDTree, backward_queries: np.ndarray,
           backward_tree: cKDTree) -> float:
    """mean d² of each query set to the other cloud's tree; the backward term only when needed."""
    forward = float(np.mean(forward_tree.query(forward_queries)[0] ** 2))
    if forward > LEAK_CD:
        return forward
    return forward + float(np.mean(backward_tree.query(backward_queries)[0] ** 2))


def min_cd_over_signed_permutations(a: Samples, b: Samples) -> float:
    """min over the 48 signed permutations P of CD(a·P, b) (squared, both ways), or a lower
    bound of it once that bound exceeds LEAK_CD.

    p ↦ sort(|p|) is 1-Lipschitz and invariant under signed permutations, so each folded
    nearest distance bounds the unfolded one from below for every P. |y − x·P| =
    |y·Pᵀ − x|, so one tree per cloud serves all 48 permutations.
    """
    q = slice(0, QUERIES)
    bound = cd_est(a.folded[q], b.folded_tree, b.folded[q], a.folded_tree)
    if bound > LEAK_CD:
        return bound
    return min(cd_est(a.points[q] @ perm, b.tree, b.points[q] @ perm.T, a.tree) for perm in SIGNED_PERMUTATIONS)


def training_meshes() -> list[tuple[str, object]]:
    from pcstream.synth import load_mesh, procedural_parts

    data = load_config(ROOT / "configs" / "train_punet.toml")["data"]
    meshes = [(Path(p).name, load_mesh(p)) for p in data["meshes"]]
    meshes += [(f"part{i}", m) for i, m in enumerate(procedural_parts(int(data["parts"]), seed=int(data["seed"])))]
    meshes += [(f"val-part{i}", m) for i, m in
               enumerate(procedural_parts(int(data["val_parts"]), seed=int(data["seed"]) + 10_000))]
    return meshes


@pytest.fixture(scope="module")
def test_set() -> list[tuple[str, Samples]]:
    from pcstream.synth import load_mesh

    folder = DATA / "meshes" / "pugan-test"
    if not folder.is_dir():
        pytest.skip(f"shared test data missing: {folder}")
    return [(p.name, Samples(unit_samples(load_mesh(p), 0))) for p in sorted(folder.glob("*.off"))]


def test_leak_check_detects_a_flipped_resampled_test_mesh(test_set):
    from pcstream.synth import load_mesh

    name, samples = test_set[0]
    mesh = load_mesh(DATA / "meshes" / "pugan-test" / name)
    flipped = type(mesh)(mesh.vertices @ SIGNED_PERMUTATIONS[13], mesh.faces)
    assert min_cd_over_signed_permutations(Samples(unit_samples(flipped, 1)), samples) < LEAK_CD


def assert_no_leak(meshes, test_set) -> None:
    for name, mesh in meshes:
        ours = Samples(unit_samples(mesh, 1))
        for test_name, theirs in test_set:
            assert min_cd_over_signed_permutations(ours, theirs) > LEAK_CD, (name, test_name)


def test_no_training_mesh_is_a_test_mesh(test_set):
    """The misc meshes and the first procedural parts (every kind); all parts: the slow twin."""
    assert_no_leak(training_meshes()[:8], test_set)


@pytest.mark.slow
def test_no_training_mesh_at_all_is_a_test_mesh(test_set):
    assert_no_leak(training_meshes(), test_set)
