"""Reference spacing: the engine's out-of-core median equals TPDn's untiled one, so TPDn's
tiled decisions equal the untiled ones on a real scan cut in at least 8 tiles."""
from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcstream.denoising.tpdn import denoise, reference_spacing
from pcstream.engine import run
from pcstream.engine.spacing import nearest_distances
from pcstream.testing import crop

LONE_STAR = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "lone-star.laz"
BOX = (2.4, 1.0)  # metres of lone-star.laz: about 10 000 points


def nearest_naive(xyz: np.ndarray, core: np.ndarray) -> list[float]:
    """Plain loops: each distinct core point's distance to the nearest other distinct point."""
    distinct = sorted({tuple(p) for p in xyz.tolist()})
    mine = sorted({tuple(p) for p, c in zip(xyz.tolist(), core.tolist()) if c})
    return sorted(min(float(np.linalg.norm(np.subtract(p, q))) for q in distinct if q != p) for p in mine)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 60), st.integers(0, 2**31), st.booleans())
def test_nearest_distances_match_the_naive_loop(n: int, seed: int, duplicates: bool) -> None:
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.uniform(0, 4, (n, 3)), 0 if duplicates else 6)
    core = rng.random(n) < 0.6
    if len({tuple(p) for p in xyz.tolist()}) < 2:
        assert len(nearest_distances(xyz, core)) == 0
        return
    assert np.allclose(np.sort(nearest_distances(xyz, core)), nearest_naive(xyz, core), rtol=0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 400), st.integers(0, 2**31), st.sampled_from([0, 1, 6]))
def test_nearest_distances_are_bit_equal_to_those_of_numpy_unique_and_a_kd_tree(n: int, seed: int,
                                                                                decimals: int) -> None:
    """The spacing (a median of these values) must not change with how the distinct rows are found."""
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.uniform(-4, 4, (n, 3)), decimals) * rng.choice([1.0, 1e-3, 1e4])
    core = rng.random(n) < 0.6
    unique, inverse = np.unique(xyz, axis=0, return_inverse=True)
    if len(unique) < 2:
        assert len(nearest_distances(xyz, core)) == 0
        return
    is_core = np.zeros(len(unique), bool)
    is_core[inverse.reshape(-1)[core]] = True
    expected = np.sort(cKDTree(unique).query(unique[is_core], k=2)[0][:, 1])
    assert np.array_equal(np.sort(nearest_distances(xyz, core)), expected)


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not LONE_STAR.exists():
        pytest.skip(f"shared test data missing: {LONE_STAR}")
    path = tmp_path_factory.mktemp("spacing") / "box.las"
    crop(LONE_STAR, path, size=BOX)
    return path


def test_tiled_tpdn_equals_untiled_with_the_exact_reference_spacing(tmp_path: Path, scan: Path) -> None:
    las = laspy.read(scan)
    xyz = np.c_[las.x, las.y, las.z]
    report = run(scan, tmp_path / "o.las", stages=("tpdn",), tile_points=1_200, scheduler="sync", memory="2GiB",
                 quiet=True, scores=str(tmp_path / "s.npy"))
    assert report["tiles"]["tasks"] >= 8
    centred = xyz - xyz.mean(axis=0)
    assert report["spacing"] == pytest.approx(reference_spacing(centred), rel=1e-12)
    rec = np.load(tmp_path / "s.npy")
    tiled = np.empty(len(xyz))
    tiled[rec["index"]] = rec["score"]
    untiled = denoise(centred)
    agree = (tiled < 0.5) == untiled.keep
    assert agree.mean() >= 0.999, agree.mean()
    # a point whose 16 neighbours lie within TPDn's fan radius (5 spacings) has its whole
    # neighbourhood inside the 20-spacing halo: its decision is the untiled one
    dist, _ = cKDTree(centred).query(centred, k=17)
    fits = dist[:, 16] <= 5 * report["spacing"]
    assert fits.mean() > 0.5 and agree[fits].all(), (fits.mean(), agree.mean(), agree[fits].mean())


@pytest.mark.parametrize("stages,measured", [(("sor",), False), (("radius",), True)])
def test_the_exact_spacing_pass_runs_only_for_stages_that_read_it(tmp_path: Path, scan: Path, stages: tuple[str, ...],
                                                                   measured: bool) -> None:
    import zarr

    store = tmp_path / "tiles"
    run(scan, tmp_path / "o.las", stages=stages, tile_points=4_000, scheduler="sync", memory="2GiB", quiet=True,
        tile_store=str(store), keep_tiles=True)
    assert ("reference_spacing" in zarr.open_group(str(store), mode="r").attrs) is measured
