"""Seeds, patches, the Voronoi merge and the ``upsample``/``generate`` API and stage.

The merge tests use a stand-in upsampler registered for the test ("replicate": each
patch point copied r times), so that exact coverage can be checked independently of
what the trained weights produce; the shipped weights get a determinism and locality
test on a real scan.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from torch import nn

from pcstream.errors import InputError
from pcstream.stages import StageContext, get_stage
from pcstream.upsampling import generate, upsample
from pcstream.upsampling.infer import BATCH_PATCHES, batch_size, default_weights, load_model
from pcstream.upsampling.ops import farthest_point_sample, gather_points, group
from pcstream.upsampling.patches import Merged, _voxel_groups, make_patches, merge, pick, voxel_seeds, voxel_seeds_at
from pcstream.upsampling.registry import Upsampler, build_model, register


class Replicate(nn.Module):
    """(B, N, 3) → (B, r·N, 3): every point r times, branch-major like PU-Net."""

    def __init__(self, ratio: int) -> None:
        super().__init__()
        self.ratio = ratio

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.repeat(1, self.ratio, 1)


register(Upsampler(name="replicate-test", build=Replicate, ratio=4, patch_size=256, weights=None, min_points=8))


@pytest.fixture
def replicate(tmp_path: Path) -> dict[str, object]:
    path = tmp_path / "empty.pt"
    torch.save({}, path)
    return {"model": "replicate-test", "weights": path}


def voxel_seeds_naive(xyz: np.ndarray, size: float) -> np.ndarray:
    lo = xyz.min(0)
    voxels: dict[tuple[int, ...], list[int]] = {}
    for i, p in enumerate(xyz):
        voxels.setdefault(tuple(int(v) for v in np.floor((p - lo) / size)), []).append(i)
    seeds = []
    for members in voxels.values():
        c = xyz[members].mean(0)
        seeds.append(min(members, key=lambda i: (float(np.linalg.norm(xyz[i] - c)), i)))
    return np.sort(np.array(seeds, dtype=np.int64))


def plane(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.random((n, 2)), np.zeros(n)])


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 60), size=st.floats(0.05, 2.0))
def test_voxel_seeds_match_naive(seed, n, size):
    xyz = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    np.testing.assert_array_equal(voxel_seeds_at(xyz, size), voxel_seeds_naive(xyz, size))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 200), size=st.floats(0.02, 2.0))
def test_voxel_groups_are_the_labels_of_unique_rows(seed, n, size):
    xyz = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    labels, count = _voxel_groups(xyz, size)
    _, want = np.unique(np.floor((xyz - xyz.min(0)) / size).astype(np.int64), axis=0, return_inverse=True)
    assert np.array_equal(labels, want.reshape(-1)) and count == want.max() + 1


def fps_direct(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """The per-pick form: distances to the last pick recomputed at every step."""
    b, n, _ = xyz.shape
    idx = torch.zeros(b, m, dtype=torch.int64)
    nearest = torch.full((b, n), float("inf"))
    last = torch.zeros(b, dtype=torch.int64)
    for i in range(1, m):
        torch.minimum(nearest, ((xyz - xyz[torch.arange(b), last].unsqueeze(1)) ** 2).sum(-1), out=nearest)
        last = nearest.argmax(1)
        idx[:, i] = last
    return idx


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), b=st.integers(1, 4), n=st.integers(2, 300), m=st.integers(0, 64))
def test_fps_equals_the_per_pick_form_bitwise(seed, b, n, m):
    xyz = torch.from_numpy(np.random.default_rng(seed).normal(size=(b, n, 3))).float()
    assert torch.equal(farthest_point_sample(xyz, min(m, n)), fps_direct(xyz, min(m, n)))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), b=st.integers(1, 3), n=st.integers(1, 50), m=st.integers(1, 20),
       k=st.integers(1, 8), c=st.integers(1, 9))
def test_gathers_equal_torch_gather(seed, b, n, m, k, c):
    gen = torch.Generator().manual_seed(seed)
    values, idx = torch.randn(b, n, c, generator=gen), torch.randint(0, n, (b, m, k), generator=gen)
    flat = idx.reshape(b, m * k)
    want = torch.gather(values, 1, flat.unsqueeze(-1).expand(-1, -1, c))
    assert torch.equal(gather_points(values, flat), want)
    assert torch.equal(group(values, idx), want.reshape(b, m, k, c))


def test_batch_size_is_capped_on_the_cpu_and_split_over_workers():
    assert batch_size(256, workers=2, memory_mb=512.0, device="cpu") == BATCH_PATCHES
    assert batch_size(256, workers=1, memory_mb=512.0, device="cuda") == 131  # 512 MiB / (16 kB × 256)
    assert batch_size(256, workers=2, memory_mb=24.0, device="cpu") == 3
    assert batch_size(256, workers=2, memory_mb=4.0, device="cpu") == 1


def test_weights_load_from_a_state_dict_or_a_training_checkpoint(tmp_path):
    state = build_model("punet").state_dict()
    torch.save(state, tmp_path / "state.pt")
    torch.save({"model": state, "step": 3, "config": {"lr": 1e-3}}, tmp_path / "checkpoint.pt")
    a, b = load_model(str(tmp_path / "state.pt")), load_model(str(tmp_path / "checkpoint.pt"))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    torch.save({"model": {"bogus": torch.zeros(1)}}, tmp_path / "bad.pt")
    with pytest.raises(InputError, match="bad.pt"):
        load_model(str(tmp_path / "bad.pt"))


@pytest.mark.parametrize("cloud", [plane(20_000), sphere(20_000)], ids=["plane", "sphere"])
def test_seed_count_is_near_the_target(cloud):
    seeds = voxel_seeds(cloud, 234)
    assert 0.75 * 234 <= len(seeds) <= 1.25 * 234
    assert len(np.unique(seeds)) == len(seeds)


def test_patches_are_unit_sphere_normalised_and_invertible():
    xyz = sphere(3000) * 1000.0 + [5e5, 4e6, 100.0]
    seeds = voxel_seeds(xyz, 30)
    p = make_patches(xyz, seeds, k=256)
    assert p.points.dtype == np.float32 and p.points.shape == (len(seeds), 256, 3)
    np.testing.assert_allclose(np.linalg.norm(p.points, axis=2).max(1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(p.points.mean(1), 0.0, atol=1e-6)
    back = p.points.astype(np.float64) * p.scale[:, None, None] + p.centre[:, None]
    _, idx = cKDTree(xyz).query(xyz[seeds], k=256)
    np.testing.assert_allclose(back, xyz[idx], atol=1e-3)  # float32 patch coordinates, metres


@pytest.mark.parametrize("cloud", [plane(6000, 1), sphere(6000, 2) * 50.0], ids=["plane", "sphere"])
def test_merge_produces_every_region_exactly_once(cloud):
    seeds = voxel_seeds(cloud, 70)
    patches = make_patches(cloud, seeds, k=256)
    outputs = np.tile(patches.points, (1, 4, 1))
    own, _ = merge(outputs, patches, cloud[seeds])
    _, source = cKDTree(cloud).query(own)
    assert np.array_equal(np.bincount(source, minlength=len(cloud)), np.full(len(cloud), 4))


def test_pick_thins_and_tops_up_exactly():
    merged = Merged(np.arange(30.0).reshape(10, 3), np.arange(30.0, 45.0).reshape(5, 3))
    assert pick(merged, 7, seed=0).shape == (7, 3)
    topped = pick(merged, 13, seed=0)
    assert np.array_equal(topped[:10], merged.own) and len(np.unique(topped[:, 0])) == 13
    with pytest.raises(ValueError, match="count"):
        pick(merged, 16, seed=0)


@pytest.mark.parametrize("cloud", [plane(4000, 3), sphere(4000, 4)], ids=["plane", "sphere"])
def test_generated_density_matches_the_input_density(cloud, replicate):
    new = generate(cloud, 4.0, **replicate)
    assert new.shape == (3 * len(cloud), 3)
    cells = np.floor(cloud / 0.25).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    inputs = np.bincount(inverse.reshape(-1), minlength=len(keys))
    lookup = {tuple(k): i for i, k in enumerate(keys)}
    # a spread point may cross into a cell the surface only grazes, which holds no input
    made = np.bincount([lookup.get(tuple(c), len(keys)) for c in np.floor(new / 0.25).astype(np.int64)],
                       minlength=len(keys) + 1)[:-1]
    busy = inputs >= 30
    ratio = made[busy] / (3.0 * inputs[busy])
    assert 0.7 < ratio.min() and ratio.max() < 1.3  # a region covered twice would read ≈ 2
    dist, _ = cKDTree(new).query(cloud)
    spacing = np.median(cKDTree(cloud).query(cloud, k=2)[0][:, 1])
    assert dist.max() < 3 * spacing  # no holes


@pytest.mark.parametrize("kwargs,total", [({"ratio": 2.5}, 2500), ({"target_count": 2345}, 2345),
                                          ({"ratio": 1.0}, 1000), ({"ratio": 10.0}, 10_000),
                                          ({"target_count": 5001}, 5001)])
def test_output_counts_are_exact(kwargs, total, replicate):
    cloud = sphere(1000, 5)
    out = upsample(cloud, **kwargs, **replicate)
    assert out.shape == (total, 3) and out.dtype == np.float64
    assert np.array_equal(out[:1000], cloud)


@pytest.mark.parametrize("n", [8, 50, 300])
def test_clouds_smaller_than_a_patch_are_upsampled(n, replicate):
    assert generate(sphere(n, 8), 4.0, **replicate).shape == (3 * n, 3)


def test_generate_is_deterministic_and_seeded(replicate):
    cloud = plane(3000, 6) * 20.0
    a, b = generate(cloud, 3.0, **replicate), generate(cloud, 3.0, **replicate)
    assert a.tobytes() == b.tobytes()
    assert generate(cloud, 3.0, seed=1, **replicate).tobytes() != a.tobytes()


@pytest.mark.parametrize("kwargs,name", [({"xyz": np.zeros((5, 2))}, "xyz"),
                                         ({"xyz": np.full((20, 3), np.nan)}, "xyz"),
                                         ({"ratio": 0.5}, "ratio"), ({"ratio": float("nan")}, "ratio"),
                                         ({"target_count": 10}, "target_count"), ({"threads": 0}, "threads"),
                                         ({"memory_mb": 0.0}, "memory_mb"),
                                         ({"xyz": np.ones((4, 3)) * np.arange(4)[:, None]}, "xyz")])
def test_bad_arguments_name_themselves(kwargs, name, replicate):
    args = {"xyz": sphere(100), **kwargs}
    with pytest.raises(ValueError, match=name):
        upsample(args.pop("xyz"), **args, **replicate)


def test_stage_declaration_and_run(replicate):
    stage = get_stage("punet")
    assert stage.generates and stage.imports == ("torch",) and stage.halo(0.5) == pytest.approx(8.0)
    cloud = plane(2000, 7)
    ctx = StageContext(core=np.ones(2000, dtype=bool), spacing=0.02, options={"ratio": 2.0, **replicate})
    result = stage.run(cloud, {}, ctx)
    assert result.generated.shape == (2000, 3) and result.keep is None


def test_pu_net_upsamples_its_smallest_patch_and_refuses_fewer_points_by_name():
    assert upsample(sphere(24, 9)).shape == (96, 3)  # 24: levels of 24, 12, 6, 3 points, 3-NN from the last
    for n in (8, 17, 23):
        with pytest.raises(ValueError, match="punet needs at least 24 points"):
            upsample(sphere(n, 9))


def test_a_cloud_of_one_repeated_point_is_upsampled_in_several_passes():
    # one voxel seed, one 256-point patch: 1 024 outputs for 6 000 asked, then the next passes
    out = upsample(np.tile([5.0, 6.0, 7.0], (2000, 1)))
    assert out.shape == (8000, 3) and np.isfinite(out).all()


@pytest.mark.parametrize("model,n", [("punet", 23), ("replicate-test", 7)])
def test_a_tile_too_small_to_upsample_passes_through_with_a_warning(model, n, replicate, caplog):
    options = {"ratio": 4.0, **(replicate if model == "replicate-test" else {})}
    ctx = StageContext(core=np.ones(n, dtype=bool), spacing=0.1, options=options)
    with caplog.at_level(logging.WARNING, logger="pcstream.upsampling.stage"):
        result = get_stage("punet").run(sphere(n, 10), {}, ctx)
    assert result.generated.shape == (0, 3) and result.keep is None
    assert f"a tile of {n} points" in caplog.text and "no points generated" in caplog.text


def test_upsampling_a_file_of_fewer_points_than_a_patch_succeeds_and_says_so(tmp_path, capsys):
    from pcstream.cli import main

    xyz = sphere(20, 11) * 10 + [5000.0, 7000.0, 100.0]  # projected-looking metres
    np.savetxt(tmp_path / "tiny.xyz", xyz, fmt="%.6f")
    assert main(["upsample", str(tmp_path / "tiny.xyz"), "-o", str(tmp_path / "out.xyz"), "--scheduler", "sync"]) == 0
    out = np.loadtxt(tmp_path / "out.xyz", skiprows=1, ndmin=2)[:, :3]  # "x y z" header
    np.testing.assert_allclose(out[np.lexsort(out.T)], xyz[np.lexsort(xyz.T)], atol=1e-6)  # the input, nothing added
    assert "a tile of 20 points with its halo, fewer than the 24 punet needs" in capsys.readouterr().err


def test_target_count_through_the_engine_writes_exactly_that_many_points(tmp_path, shared):
    from pcstream.cli import main
    from pcstream.engine import run
    from pcstream.errors import InputError

    laspy = pytest.importorskip("laspy")
    src, out, report = shared("las", "simple.las"), tmp_path / "out.las", tmp_path / "r.json"
    assert main(["upsample", str(src), "-o", str(out), "--target-count", "5000", "--tile-points", "150",
                 "--scheduler", "sync", "--report", str(report), "-q"]) == 0
    before, after = laspy.read(src), laspy.read(out)
    synthetic = np.asarray(after.synthetic, dtype=bool)
    assert after.header.point_count == 5000 and int(synthetic.sum()) == 5000 - before.header.point_count
    real = ~synthetic
    assert sorted(zip(after.X[real], after.Y[real], after.Z[real])) == sorted(zip(before.X, before.Y, before.Z))
    rep = json.loads(report.read_text())
    assert rep["tiles"]["tasks"] >= 8 and rep["surplus_generated"] > 0
    assert main(["upsample", str(src), "-o", str(tmp_path / "x.las"), "--target-count", "1000", "-q"]) == 2  # < inputs
    # --device left out does not override a stage option (its default used to be "cpu", always set)
    assert main(["upsample", str(src), "-o", str(tmp_path / "x.las"), "--stage-option", "punet.device=tpu", "-q"]) == 2
    with pytest.raises(InputError, match="punet must be the last stage"):
        run(src, tmp_path / "y.las", stages=("punet", "tpdn"), stage_options={"punet": {"target_count": 5000}},
            scheduler="sync", quiet=True)
    assert not (tmp_path / "y.las").exists()


def test_run_target_count_counts_the_whole_output_after_removals(tmp_path, shared):
    """The default pipeline (TPDn removes points, smooth moves them, PU-Net adds) meets an
    exact count of all output points: kept inputs plus generated ones."""
    from pcstream.cli import main

    laspy = pytest.importorskip("laspy")
    src, out, report = shared("las", "simple.las"), tmp_path / "out.las", tmp_path / "r.json"
    assert main(["run", str(src), "-o", str(out), "--target-count", "4500", "--tile-points", "300",
                 "--scheduler", "sync", "--report", str(report), "-q"]) == 0
    rep, after = json.loads(report.read_text()), laspy.read(out)
    assert rep["stages"]["tpdn"]["removed"] > 0 and rep["tiles"]["tasks"] >= 4
    assert after.header.point_count == 4500 == rep["output_points"]
    kept = laspy.read(src).header.point_count - rep["stages"]["tpdn"]["removed"]
    assert int(np.asarray(after.synthetic, bool).sum()) == 4500 - kept


@pytest.mark.parametrize("even", [False, True])
def test_every_generated_point_on_real_lidar_lies_within_two_dataset_spacings_of_an_input(tmp_path, shared, even):
    """autzen_trim's isolated returns (walls seen edge-on, wires: six nearest neighbours tens
    of feet away) used to let refinement place points 12.8 ft from every input, 6.4 ft under
    the lowest; the bound is REACH·GAP = 2 times the dataset spacing the report gives. The
    even thinning (punet.even) picks among points that each keep that bound."""
    from pcstream.cli import main
    from pcstream.upsampling.surface import GAP, REACH

    laspy = pytest.importorskip("laspy")
    src, out, report = shared("las", "autzen_trim.laz"), tmp_path / "out.laz", tmp_path / "r.json"
    even_option = ["--stage-option", "punet.even=true"] if even else []
    assert main(["upsample", str(src), "-o", str(out), "--scheduler", "sync", "--report", str(report), "-q",
                 *even_option]) == 0
    before, after = laspy.read(src), laspy.read(out)
    spacing = json.loads(report.read_text())["spacing"]
    inputs = np.column_stack([before.x, before.y, before.z])
    synthetic = np.asarray(after.synthetic, dtype=bool)
    new = np.column_stack([after.x, after.y, after.z])[synthetic]
    # tiled (2 tasks, as a LocalCluster run): each tile keeps the new points its core owns, so
    # the ratio holds to a fraction of a percent (--target-count makes it exact)
    assert abs(len(new) - 3 * len(inputs)) < 0.005 * 3 * len(inputs)
    bound = REACH * GAP * spacing + np.linalg.norm(after.header.scales) / 2  # the output's rounding
    dist, _ = cKDTree(inputs).query(new)
    assert dist.max() <= bound
    assert (new >= inputs.min(axis=0) - bound).all() and (new <= inputs.max(axis=0) + bound).all()


def test_shipped_weights_on_a_real_scan_are_deterministic_and_local(shared):
    laspy = pytest.importorskip("laspy")
    las = laspy.read(shared("las", "autzen_trim.laz"))
    xyz = np.column_stack([las.x, las.y, las.z])
    centre = xyz[len(xyz) // 2]
    _, idx = cKDTree(xyz).query(centre, k=5000)
    crop = xyz[np.sort(idx)]
    try:
        default_weights()
    except Exception as err:  # ProcessingError when the package ships no weights yet
        pytest.skip(str(err))
    a = generate(crop, 4.0, threads=2)
    assert a.tobytes() == generate(crop, 4.0, threads=2).tobytes()
    assert a.tobytes() == generate(crop, 4.0, threads=1).tobytes()  # single-threaded ops in every worker
    dist, _ = cKDTree(crop).query(a)
    spacing = np.median(cKDTree(crop).query(crop, k=2)[0][:, 1])
    assert a.shape == (15_000, 3) and np.percentile(dist, 95) < 3 * spacing
