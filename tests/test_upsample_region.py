"""``generate(..., region=)``: PU-Net work follows a tile's core, the core's result does not change.

Uses the "replicate" stand-in upsampler (each patch point copied r times) so that counts and
coverage are exact properties of the seeding, the cell choice and the merge; a counting
variant records the patches that reach the model.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcstream.stages import StageContext, get_stage
from pcstream.upsampling import generate
from pcstream.upsampling.patches import region_cells
from pcstream.upsampling.registry import Upsampler, register


class Counting(torch.nn.Module):
    """Replicate r times, recording the patches of every forward."""

    seen: list[int] = []

    def __init__(self, ratio: int) -> None:
        super().__init__()
        self.ratio = ratio

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        Counting.seen.append(x.shape[0])
        return x.repeat(1, self.ratio, 1)


register(Upsampler(name="counting-test", build=Counting, ratio=4, patch_size=256, weights=None, min_points=8))


@pytest.fixture
def counting(tmp_path: Path) -> dict[str, object]:
    path = tmp_path / "empty.pt"
    torch.save({}, path)
    Counting.seen.clear()
    return {"model": "counting-test", "weights": path, "threads": 1}


def plane(half: float, seed: int = 0, density: float = 4000.0) -> np.ndarray:
    """A plane z = 0.1·x·y over [-half, half]², ``density`` points per unit area."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half, half, (int(density * (2 * half) ** 2), 2))
    return np.column_stack([xy, 0.1 * xy[:, 0] * xy[:, 1]])


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def in_box(xyz: np.ndarray, half: float) -> np.ndarray:
    return (np.abs(xyz[:, :2]) < half).all(1)


def region_cells_naive(xyz: np.ndarray, seeds: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kept: set[int] = set()
    owner = []
    for i, p in enumerate(xyz):
        order = np.argsort([float(np.sum((p - xyz[s]) ** 2)) for s in seeds], kind="stable")
        owner.append(int(order[0]))
        if region[i]:
            kept.update(int(j) for j in order[:2])
    return np.array(sorted(kept), dtype=np.int64), np.isin(owner, sorted(kept))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 80), seeds=st.integers(1, 12), p=st.floats(0.0, 1.0))
def test_region_cells_match_naive(seed, n, seeds, p):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (n, 3))
    idx = np.sort(rng.choice(n, size=min(seeds, n), replace=False))
    region = rng.random(n) < p
    cells = region_cells(xyz, idx, region)
    kept, served = region_cells_naive(xyz, idx, region)
    assert np.array_equal(cells.kept, kept) and np.array_equal(cells.served, served)


def grid_counts(xyz: np.ndarray, half: float, cell: float) -> np.ndarray:
    keys = np.floor((xyz[in_box(xyz, half), :2] + half) / cell).astype(np.int64)
    side = int(round(2 * half / cell))
    return np.bincount(keys[:, 0] * side + keys[:, 1], minlength=side * side)


@pytest.mark.parametrize("even", [False, True])
@pytest.mark.parametrize("ratio", [4.0, 2.5, 10.0])
def test_core_box_gets_the_same_points_with_region(ratio, even, counting):
    cloud, core = plane(0.6, 1), 0.3
    full = generate(cloud, ratio, even=even, **counting)
    part = generate(cloud, ratio, region=in_box(cloud, core), even=even, **counting)
    a, b = full[in_box(full, core)], part[in_box(part, core)]
    assert abs(len(b) - len(a)) <= 0.02 * len(a)
    ca, cb = grid_counts(a, core, 0.05), grid_counts(b, core, 0.05)
    assert ca.min() > 0 and np.all(cb[ca > 0] > 0)  # no holes
    da, db = grid_counts(a, core, 0.1), grid_counts(b, core, 0.1)
    # the same density everywhere in the box, up to the random thinning (a cell made twice: +da)
    assert np.all(np.abs(db - da) <= 4 * np.sqrt(2 * da)) and da.min() > 30  # cells full enough to compare
    assert len(part) < 0.6 * len(full)  # the halo, beyond the cells serving the core, is not made


def test_patches_follow_the_core_not_the_halo(counting):
    work = []
    for half in (0.5, 0.8, 1.2):
        cloud = plane(half, 2)
        Counting.seen.clear()
        generate(cloud, 4.0, region=in_box(cloud, 0.4), **counting)
        part = sum(Counting.seen)
        Counting.seen.clear()
        generate(cloud, 4.0, **counting)
        work.append((part, sum(Counting.seen)))
    parts, fulls = np.array(work).T
    assert parts.max() <= 1.3 * parts.min()  # the same core: about the same work
    assert np.all(np.diff(parts / fulls) < 0) and parts[-1] < 0.25 * fulls[-1]  # core area: 0.11 of it


@pytest.mark.parametrize("cloud", [plane(0.4, 3), sphere(4000, 4)], ids=["plane", "sphere"])
def test_an_all_true_region_is_no_region(cloud, counting):
    whole = generate(cloud, 4.0, **counting)
    assert generate(cloud, 4.0, region=np.ones(len(cloud), bool), **counting).tobytes() == whole.tobytes()
    assert generate(cloud, 4.0, region=np.zeros(len(cloud), bool), **counting).shape == (0, 3)


def test_region_is_deterministic_and_local_on_a_sphere(counting):
    cloud = sphere(8000, 5)
    region = cloud[:, 2] > 0.5
    a = generate(cloud, 4.0, region=region, **counting)
    assert a.tobytes() == generate(cloud, 4.0, region=region, **counting).tobytes()
    cap = a[a[:, 2] > 0.5]
    full = generate(cloud, 4.0, **counting)
    assert abs(len(cap) - (full[:, 2] > 0.5).sum()) <= 0.02 * len(cap)
    spacing = np.median(cKDTree(cloud).query(cloud, k=2)[0][:, 1])
    assert cKDTree(a).query(cloud[region])[0].max() < 3 * spacing  # every region point is covered


@pytest.mark.parametrize("kwargs,name", [({"region": np.ones(99, bool)}, "region"),
                                         ({"region": np.ones(100)}, "region"),
                                         ({"region": np.ones(100, bool), "target_count": 300}, "target_count")])
def test_bad_regions_name_themselves(kwargs, name, counting):
    with pytest.raises(ValueError, match=name):
        generate(sphere(100), 4.0, **kwargs, **counting)


def test_the_stage_upsamples_only_around_the_core(counting):
    cloud = plane(0.6, 6)
    core = in_box(cloud, 0.3)
    ctx = StageContext(core=core, spacing=0.016, options={"ratio": 4.0, "model": "counting-test",
                                                          "weights": counting["weights"]})
    new = get_stage("punet").run(cloud, {}, ctx).generated
    assert new.tobytes() == generate(cloud, 4.0, region=core, **counting).tobytes()


def test_shipped_weights_make_the_same_core_on_a_real_scan(shared):
    laspy = pytest.importorskip("laspy")
    from pcstream.upsampling.infer import default_weights

    try:
        default_weights()
    except Exception as err:  # ProcessingError when the package ships no weights yet
        pytest.skip(str(err))
    las = laspy.read(shared("las", "autzen_trim.laz"))
    xyz = np.column_stack([las.x, las.y, las.z])
    _, idx = cKDTree(xyz[:, :2]).query(xyz[len(xyz) // 2, :2], k=6000)
    crop = xyz[np.sort(idx)] - xyz[idx[0]]
    half = np.quantile(np.abs(crop[:, :2]).max(1), 0.3)
    region = (np.abs(crop[:, :2]) <= half).all(1)
    full, part = generate(crop, 4.0, threads=2), generate(crop, 4.0, region=region, threads=2)
    a, b = ((np.abs(p[:, :2]) <= half).all(1).sum() for p in (full, part))
    assert abs(int(b) - int(a)) <= 0.02 * a and len(part) < 0.75 * len(full)  # 70 cells: a wide ring
