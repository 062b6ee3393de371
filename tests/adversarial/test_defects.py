"""One test per hardening defect that the sweep, the fuzzing and the fault runs do not show
on their own: locks, planted links, checkpoints that would run code, Ctrl-C in a LAZ write,
a broken pipe, an unreadable input, batch interrupts, and the smaller messages."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from pcstream.cli import main
from pcstream.errors import InputError
from pcstream.files import Lock, create_temporary, temporaries
from pcstream.testing import default_sigint, replicate
from pcstream.tiling.grid import TileGrid

PCSTREAM = [sys.executable, "-m", "pcstream"]


def start(*argv: str, **kwargs: object) -> subprocess.Popen[str]:
    return subprocess.Popen([*PCSTREAM, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=default_sigint, **kwargs)  # type: ignore[call-overload]


def wait_for(condition: object, proc: subprocess.Popen[str], timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.002)


@pytest.fixture(scope="module")
def big_laz(adversarial: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """990 000 points: nine side-by-side copies of autzen_trim.laz (a run long enough to meet)."""
    path = tmp_path_factory.mktemp("big") / "big.laz"
    replicate(adversarial.DATA / "las" / "autzen_trim.laz", path, 9)
    return path


# 1. --restart deletes only what a tile store's marker proves is one

def test_restart_never_deletes_a_directory_that_is_not_a_tile_store(adversarial: ModuleType, tmp_path: Path) -> None:
    d = tmp_path / "d"
    d.mkdir()
    shutil.copyfile(adversarial.DATA / "las" / "simple.las", d / "scan.las")
    code = main(["denoise", str(d / "scan.las"), "-o", str(tmp_path / "o.las"), "--tile-store", str(d), "--restart",
                 "-q", "--scheduler", "sync"])
    assert code == 2 and sorted(p.name for p in d.iterdir()) == ["scan.las"]


def test_restart_removes_a_store_but_keeps_strangers_and_says_so(adversarial: ModuleType, tmp_path: Path) -> None:
    src, store = adversarial.DATA / "las" / "simple.las", tmp_path / "store"
    common = ["-q", "--scheduler", "sync", "--tile-store", str(store), "--tile-points", "200"]
    assert main(["denoise", str(src), "-o", str(tmp_path / "a.las"), "--keep-tiles", *common]) == 0
    (store / "mine.txt").write_text("keep me")
    assert main(["denoise", str(src), "-o", str(tmp_path / "b.las"), "--restart", *common]) == 2
    assert (store / "mine.txt").read_text() == "keep me" and (store / "zarr.json").exists()


def test_a_store_to_rebuild_with_strangers_in_it_is_refused_and_kept(adversarial: ModuleType, tmp_path: Path) -> None:
    import zarr

    src, store = adversarial.DATA / "las" / "simple.las", tmp_path / "store"
    common = ["-q", "--scheduler", "sync", "--tile-store", str(store), "--tile-points", "200"]
    assert main(["denoise", str(src), "-o", str(tmp_path / "a.las"), "--keep-tiles", *common]) == 0
    zarr.open_group(str(store), mode="r+").attrs["tiled"] = False  # as a run killed while tiling leaves it
    (store / "mine.txt").write_text("keep me")
    assert main(["denoise", str(src), "-o", str(tmp_path / "b.las"), *common]) == 2
    assert (store / "mine.txt").read_text() == "keep me" and not (tmp_path / "b.las").exists()


# 2. no code from data: every loader refuses a payload

def test_no_checkpoint_loader_runs_a_crafted_payload(adversarial: ModuleType, tmp_path: Path) -> None:
    from pcstream.upsampling.checkpoint import load_checkpoint
    from pcstream.upsampling.export import export
    from pcstream.upsampling.infer import load_model

    crafted = adversarial.kinds()  # the sweep's crafted checkpoint
    kind = next(k for k in crafted if k.name == "weights: a pickle that runs code")
    path = kind.build(tmp_path)
    for load in (lambda: load_checkpoint(path), lambda: load_model(str(path)),
                 lambda: export(path, tmp_path / "w", log_csv=tmp_path / "log.csv")):
        with pytest.raises(InputError, match="refused: it holds objects other than tensors"):
            load()
    assert not (tmp_path / adversarial.PAYLOAD_MARK).exists() and not (tmp_path / "w").exists()


def test_training_refuses_a_crafted_checkpoint_before_building_its_data(adversarial: ModuleType,
                                                                         tmp_path: Path) -> None:
    from pcstream.upsampling.train import load_config, train

    kind = next(k for k in adversarial.kinds() if k.name == "weights: a pickle that runs code")
    _, _ = adversarial.prepare(tmp_path, kind)
    cfg = load_config(tmp_path / "train.toml")
    with pytest.raises(InputError, match="refused"):
        train(cfg)
    assert not (tmp_path / adversarial.PAYLOAD_MARK).exists()


def test_tile_store_arrays_are_read_without_pickles(tmp_path: Path) -> None:
    from pcstream.engine.carry import load_carry
    from pcstream.engine.plan import TaskSpec

    spec = TaskSpec(0, 0, 1)
    carry = tmp_path / "carry" / "tile-000000-part-000-stage-0.npz"
    carry.parent.mkdir()
    np.savez(carry, __input_digest__=np.array([object()], dtype=object), x=np.zeros(3))
    assert load_carry(tmp_path, spec, 0, "digest") is None  # refused (recomputed), never unpickled


def test_cached_training_patches_and_tile_results_are_read_without_pickles(adversarial: ModuleType,
                                                                            tmp_path: Path) -> None:
    import hashlib

    from pcstream.tiling.location import Location
    from pcstream.tiling.store import TileStore, read_result
    from pcstream.upsampling.data import load_or_build

    payload = adversarial._Payload(str(tmp_path / adversarial.PAYLOAD_MARK))
    data = {"seed": 0}
    key = hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]
    np.savez(tmp_path / f"patches-{key}.npz", train_gt=np.array([payload], dtype=object), names=np.array("{}"))
    with pytest.raises(ValueError, match="allow_pickle"):
        load_or_build(data, tmp_path)
    result = tmp_path / "store" / "results" / "tile-000000"
    result.mkdir(parents=True)
    np.save(result / "part-000-attempt-x.npy", np.array([payload], dtype=object), allow_pickle=True)
    (result / "part-000.done.json").write_text(json.dumps({"attempt": "part-000-attempt-x.npy"}))
    store = TileStore(Location(tmp_path / "store"), None, np.zeros(2, np.int64), (), {})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="allow_pickle"):
        read_result(store, 0, 0)
    assert not (tmp_path / adversarial.PAYLOAD_MARK).exists()


# 3. a halo far wider than the tiles: the neighbour lists stay bounded and fast

def test_neighbours_of_tiles_far_narrower_than_the_halo_stay_within_the_grid() -> None:
    grid = TileGrid((0.0, 0.0, 0.0), (1 / 64, 1 / 64, 1.0), (64, 64, 1), (17.3, 17.3, 17.3))
    start = time.perf_counter()
    neighbours = grid.neighbours(0)
    assert sorted(neighbours) == neighbours and len(neighbours) == 64 * 64 - 1
    line = TileGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (262_144, 1, 1), (5000.0, 5000.0, 5000.0))
    assert len(line.neighbours(100_000)) == 10_000
    assert time.perf_counter() - start < 5


# 7. two runs on one output or one tile store; a stale lock

def test_a_second_run_on_the_same_output_or_store_is_refused_naming_the_first(big_laz: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.laz"
    first = start("denoise", str(big_laz), "-o", str(out), "--method", "sor", "--scheduler", "sync", "-q")
    wait_for(lambda: (tmp_path / ".out.laz.tiles").exists(), first)
    same_output = start("denoise", str(big_laz), "-o", str(out), "--method", "sor", "--scheduler", "sync", "-q")
    same_store = start("denoise", str(big_laz), "-o", str(tmp_path / "other.laz"), "--tile-store",
                       str(tmp_path / ".out.laz.tiles"), "--scheduler", "sync", "-q")
    for proc, what in ((same_output, "output"), (same_store, "tile store")):
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, err
        assert err.strip() == err.strip().splitlines()[0]  # one line
        assert f"the {what} is in use by pcstream run pid {first.pid} on host" in err, err
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.laz"]


def test_a_stale_lock_and_a_killed_runs_temporaries_are_taken_over(adversarial: ModuleType, tmp_path: Path) -> None:
    out = tmp_path / "out.ply"
    (tmp_path / ".out.ply.lock").write_text(json.dumps({"pid": 999_999, "host": "elsewhere", "started": 0}))
    fd, stale = create_temporary(out)
    os.close(fd)
    assert main(["convert", str(adversarial.DATA / "las" / "simple.las"), "-o", str(out), "-q"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"] and not stale.exists()


def test_taking_over_a_lock_spares_the_temporaries_of_other_outputs(tmp_path: Path) -> None:
    mine, theirs = create_temporary(tmp_path / "out.laz"), create_temporary(tmp_path / "out.laz.ply")
    for fd, _ in (mine, theirs):
        os.close(fd)
    with Lock(tmp_path / "out.laz"):
        assert not mine[1].exists() and theirs[1].exists()


def test_a_planted_lock_link_is_refused_and_its_target_kept(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / ".out.las.lock").symlink_to(victim)
    with pytest.raises(InputError, match="is a symbolic link"):
        Lock(tmp_path / "out.las").acquire()
    assert victim.read_text() == "precious"


# 10. temporaries: exclusive, unpredictable, never through a planted link

def test_planted_links_at_the_old_temporary_names_are_never_written_through(adversarial: ModuleType,
                                                                            tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for pid in range(os.getpid() - 50, os.getpid() + 50):  # the names a predictable scheme would pick
        (tmp_path / f".out.ply.{pid}.partial").symlink_to(victim)
    assert main(["convert", str(adversarial.DATA / "las" / "simple.las"), "-o", str(tmp_path / "out.ply"), "-q"]) == 0
    assert victim.read_text() == "precious"
    names = set()
    for _ in range(20):
        fd, path = create_temporary(tmp_path / "x.las")
        os.close(fd)
        names.add(path.name)
        assert path.stat().st_nlink == 1 and not path.is_symlink()
    assert len(names) == 20 and len(temporaries(tmp_path / "x.las")) == 20


# 9. Ctrl-C while writing a LAZ: exit 130, nothing left

def test_ctrl_c_during_a_laz_conversion_exits_130_and_leaves_nothing(big_laz: Path, tmp_path: Path) -> None:
    big_las = tmp_path / "big.las"
    assert main(["convert", str(big_laz), "-o", str(big_las), "-q"]) == 0
    out = tmp_path / "out" / "copy.laz"
    out.parent.mkdir()
    proc = start("convert", str(big_las), "-o", str(out), "-q")
    wait_for(lambda: any(p.name.endswith(".partial") and p.stat().st_size > 200_000 for p in out.parent.iterdir()), proc)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip() == "pcstream: interrupted (SIGINT); no output was written", err
    assert list(out.parent.iterdir()) == []


# 6 / 13. Ctrl-C to the whole group with worker processes: no worker traceback, no process left

def test_ctrl_c_to_the_group_stops_the_workers_quietly(big_laz: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.laz"
    proc = start("denoise", str(big_laz), "-o", str(out), "--workers", "2", "--threads", "1", "-q")
    wait_for(lambda: len(list((tmp_path / ".out.laz.tiles").glob("results/tile-*/*.done.json"))) >= 1, proc, 120)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == "pcstream: interrupted (SIGINT); no output was written", err
    time.sleep(0.5)
    assert subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True).stdout == b""


# 14. the smaller ones

def _as_nobody(argv: list[str]) -> tuple[int, str]:
    """``main(argv)`` in a forked child that dropped root for the user nobody (as root; as
    another user, in a child as that user): its exit code and stderr."""
    import contextlib
    import io

    import pcstream.info  # noqa: F401 - imported before the fork: the child may not read the interpreter's files

    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 99
        try:
            os.close(read)
            if os.geteuid() == 0:
                os.setgroups([])
                os.setgid(65534)
                os.setuid(65534)
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(argv)
            os.write(write, err.getvalue().encode())
        finally:
            os._exit(code)
    os.close(write)
    with os.fdopen(read) as fh:
        err = fh.read()
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), err


def test_an_unreadable_input_exits_2_naming_it(adversarial: ModuleType) -> None:
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="pcstream-eacces-"))
    try:
        os.chmod(d, 0o755)
        src = d / "secret.las"
        shutil.copyfile(adversarial.DATA / "las" / "simple.las", src)
        os.chmod(src, 0o000)
        code, err = _as_nobody(["info", str(src)])
        assert code == 2, err
        assert err.strip() == f"pcstream: error: {src}: cannot read the file (permission denied)"
    finally:
        shutil.rmtree(d)


def test_a_closed_pipe_ends_info_quietly(adversarial: ModuleType) -> None:
    files = [str(adversarial.DATA / "las" / name) for name in ("simple.las", "simple.laz", "autzen_trim.laz")] * 50
    done = subprocess.run(f"{' '.join(PCSTREAM)} info {' '.join(files)} | head -3", shell=True, capture_output=True,
                          text=True, executable="/bin/bash")
    assert len(done.stdout.splitlines()) == 3 and done.stderr == "", done.stderr


def test_memory_messages_round_up_and_warn_past_the_machine(adversarial: ModuleType, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    src, out = str(adversarial.DATA / "las" / "simple.las"), str(tmp_path / "x.las")
    assert main(["denoise", src, "-o", out, "--memory", "64MiB", "--dry-run"]) == 2
    need = int(capsys.readouterr().err.split("needs at least ")[1].split(" MiB")[0].replace(",", ""))
    assert main(["denoise", src, "-o", out, "--memory", f"{need}MiB", "--dry-run", "-q"]) == 0
    capsys.readouterr()
    assert main(["denoise", src, "-o", out, "--memory", "1e30", "--dry-run"]) == 0
    assert "more than this machine's" in capsys.readouterr().err


def test_eval_json_has_no_nan(adversarial: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    one = adversarial.DATA / "las" / "simple.las"
    assert main(["eval", str(one), "--gt-points", str(one), "--json"]) == 0
    json.loads(capsys.readouterr().out, parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))


def test_an_interrupted_batch_keeps_what_finished_in_its_manifest(big_laz: Path, tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    for i in range(4):
        shutil.copyfile(big_laz, src / f"part{i}.laz")
    out = tmp_path / "out"
    out.mkdir()
    proc = start("convert", str(src), "--format", "las", "-o", str(out), "-q", "--memory", "1GiB")
    wait_for(lambda: len([p for p in out.iterdir() if p.suffix == ".las"]) >= 1, proc, 120)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    rows = json.loads((out / "manifest.json").read_text())["files"]
    done = [r for r in rows if r["status"] == "ok"]
    assert f"{len(done)} of 4 conversions had finished and are kept" in err, err
    assert {r["status"] for r in rows} <= {"ok", "interrupted"} and len(rows) == 4
    assert sorted(p.name for p in out.iterdir()) == sorted([Path(r["output"]).name for r in done] + ["manifest.json"])
    rerun = start("convert", str(src), "--format", "las", "-o", str(out), "-q", "--memory", "1GiB")
    _, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    assert {r["status"] for r in json.loads((out / "manifest.json").read_text())["files"]} <= {"ok", "skipped"}


def test_las_to_las_says_when_it_recounts_the_returns(adversarial: ModuleType, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["convert", str(adversarial.DATA / "las" / "epsg_4326.las"), "-o", str(tmp_path / "o.las")]) == 0
    assert "point counts by return [5380] differ from its records' [0]" in capsys.readouterr().err


def test_a_stop_signal_while_a_lock_is_taken_waits_until_it_is_held_and_then_frees_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # SIGTERM landing between making the lock file and holding it left the file behind
    import pcstream.cli as cli
    from pcstream.errors import Interrupted

    target = tmp_path / "out.laz"
    claim = Lock._claim

    def signalled_claim(self: Lock) -> None:
        os.kill(os.getpid(), signal.SIGTERM)  # the handler runs now, inside the section
        assert self.path.exists()
        claim(self)

    monkeypatch.setattr(Lock, "_claim", signalled_claim)
    monkeypatch.setattr(cli, "_received", [])
    monkeypatch.setattr(cli, "_deferred", [])
    previous = signal.signal(signal.SIGTERM, cli._stop)
    held = []
    try:
        with pytest.raises(Interrupted):
            with Lock(target) as lock:
                held.append(lock.path.exists())
                for _ in range(500):  # the deferred signal arrives here, once the lock is held
                    time.sleep(0.01)
                held.append("not stopped")
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert held == [True] and list(tmp_path.iterdir()) == []
