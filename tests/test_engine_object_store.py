"""A tile store at an fsspec URL: an S3 bucket on a real S3-compatible HTTP server on loopback.

The server is moto's (``python -m moto.server``), a separate process speaking the S3 REST
API over HTTP; pcstream reaches it through s3fs and botocore exactly as it would reach AWS,
configured only by the standard environment (``AWS_ENDPOINT_URL_S3`` and credentials), which
the Dask workers started here inherit.
"""
from __future__ import annotations

import hashlib
import json
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pcstream.engine import run
from pcstream.testing import dask_cluster, default_sigint, free_port
from pcstream.tiling.location import Location, is_url

pytest.importorskip("s3fs", reason="the S3 tests need s3fs (pip install 'pcstream[s3]')")
pytest.importorskip("moto.server", reason="the S3 tests need moto's server (pip install 'moto[s3]' flask flask-cors)")

OPTIONS = dict(stages=("tpdn", "smooth"), memory="2GiB", quiet=True)


def _wait_for(port: int, seconds: float = 30.0) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.fixture(scope="module")
def s3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """An S3 server for this module, and the environment that points s3fs at it. One for
    all the tests: fsspec keeps a filesystem per set of arguments, and the endpoint is not one."""
    port = free_port()
    with open(tmp_path_factory.mktemp("s3") / "s3.log", "w") as log:
        server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                                  stdout=log, stderr=log)
    try:
        _wait_for(port)
        with pytest.MonkeyPatch.context() as env:
            for name, value in {"AWS_ENDPOINT_URL_S3": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "pcstream",
                                "AWS_SECRET_ACCESS_KEY": "pcstream", "AWS_DEFAULT_REGION": "us-east-1"}.items():
                env.setenv(name, value)
            yield
    finally:
        server.terminate()
        server.wait(timeout=30)


@pytest.fixture
def s3(s3_server: None) -> Location:
    """A new, empty bucket; its location (``s3://BUCKET``)."""
    bucket = Location(f"s3://pcstream-{uuid.uuid4().hex[:12]}")
    bucket.fs.mkdir(bucket.path)
    return bucket


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_location_reads_writes_lists_and_removes_on_s3_as_on_a_local_disk(tmp_path: Path, s3: Location) -> None:
    for root in (Location(tmp_path / "data[1]" / "store"), s3 / "store"):  # a name that is not a pattern
        root.makedirs()
        (root / "a").makedirs()
        (root / "a" / "x.bin").write_bytes(b"12345")
        (root / "a" / "y.npy").save_array(np.arange(4))
        (root / "b.json").write_bytes(b"{}")
        assert root.names() == ["a", "b.json"]
        assert [p.name for p in root.glob("a/*")] == ["x.bin", "y.npy"]
        assert (root / "a" / "x.bin").read_bytes() == b"12345"
        assert (root / "a" / "y.npy").load_array().tolist() == [0, 1, 2, 3]
        assert root.size() == 5 + (root / "a" / "y.npy").fs.size((root / "a" / "y.npy").path) + 2
        (root / "a").remove()
        assert root.names() == ["b.json"] and not (root / "a" / "x.bin").exists()
        root.remove()
        assert not root.exists()
    assert is_url("s3://b/k") and not is_url("/data/x") and not is_url("file:///data/x")
    assert Location("file:///data/x") == Location("/data/x")
    assert Location("s3://b/k/").parent == Location("s3://b") == Location("s3://b").parent  # a bucket is its own
    assert Location("rel").url == str(Path.cwd() / "rel")  # a worker runs elsewhere: paths travel absolute


def test_a_run_with_its_tile_store_on_s3_writes_the_bytes_of_a_local_store(tmp_path: Path, shared,
                                                                          s3: Location) -> None:
    src = shared("las", "autzen_trim.laz")
    local = run(src, tmp_path / "local.laz", **OPTIONS)
    remote = run(src, tmp_path / "remote.laz", tile_store=f"{s3}/runs/one", **OPTIONS)
    assert _sha(tmp_path / "remote.laz") == _sha(tmp_path / "local.laz")
    assert remote["tiles"]["tasks"] == local["tiles"]["tasks"] >= 2
    assert s3.names() == []  # the store is removed from the bucket on success
    assert sorted(p.name for p in tmp_path.iterdir()) == ["local.laz", "remote.laz"]  # no spill left


def test_a_kept_store_on_s3_resumes_without_tiling_again(tmp_path: Path, shared, s3: Location) -> None:
    src = shared("las", "autzen_trim.laz")
    store = s3 / "kept"
    first = run(src, tmp_path / "first.laz", tile_store=str(store), keep_tiles=True, **OPTIONS)
    assert {"pcstream-tile-store.json", "zarr.json", "points", "index", "results"} <= set(store.names())
    assert len(store.glob("results/tile-*/part-*.done.json")) == first["tiles"]["tasks"]
    again = run(src, tmp_path / "again.laz", tile_store=str(store), **OPTIONS)
    assert again["tiles"]["resumed"] == first["tiles"]["tasks"]
    assert _sha(tmp_path / "again.laz") == _sha(tmp_path / "first.laz")
    assert not store.exists()


def test_a_cluster_without_a_shared_filesystem_runs_on_an_s3_store(tmp_path: Path, shared, s3: Location) -> None:
    src = shared("las", "autzen_trim.laz")
    elsewhere = tmp_path / "workers"  # the workers' own directory: nothing of the run may land there
    elsewhere.mkdir()
    with dask_cluster(tmp_path, cwd=elsewhere) as (address, _):
        report = run(src, tmp_path / "cluster.laz", scheduler=address, tile_store=f"{s3}/cluster", **OPTIONS)
    run(src, tmp_path / "sync.laz", scheduler="sync", **OPTIONS)
    assert _sha(tmp_path / "cluster.laz") == _sha(tmp_path / "sync.laz")
    assert sum(k.startswith("worker") for k in report["peak_rss_bytes"]["processes"]) == 2
    assert list(elsewhere.iterdir()) == [] and s3.names() == []


@pytest.mark.parametrize("url, needle", [
    ("s3://no-such-bucket-here/tiles", "cannot write the tile store there"),
    ("nosuchprotocol://bucket/tiles", "cannot write the tile store there"),
])
def test_a_tile_store_url_that_cannot_be_written_is_refused_before_any_work(tmp_path: Path, shared, s3: Location,
                                                                           url: str, needle: str) -> None:
    out = tmp_path / "out.laz"
    done = subprocess.run([sys.executable, "-m", "pcstream", "denoise", str(shared("las", "autzen_trim.laz")),
                           "-o", str(out), "--tile-store", url, "-q"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and url in lines[0] and needle in lines[0], done.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_an_interrupted_run_names_its_kept_s3_store_and_how_to_remove_it(tmp_path: Path, shared,
                                                                        s3: Location) -> None:
    store = s3 / "interrupted"
    out = tmp_path / "out.laz"
    report = tmp_path / "report.json"
    proc = subprocess.Popen([sys.executable, "-m", "pcstream", "run", str(shared("las", "autzen_trim.laz")), "-o",
                             str(out), "--tile-store", str(store), "--memory", "2GiB", "--report", str(report), "-q"],
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    deadline = time.monotonic() + 300
    while not store.glob("results/tile-*/part-*.done.json") and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"the tile store {store}" in err and f"delete everything under {store}" in err
    assert "rerun the same command to resume" in err and not out.exists()
    resumed = subprocess.run([sys.executable, "-m", "pcstream", "run", str(shared("las", "autzen_trim.laz")), "-o",
                              str(out), "--tile-store", str(store), "--memory", "2GiB", "--report", str(report),
                              "-q"], capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(report.read_text())["tiles"]["resumed"] >= 1 and not store.exists()
