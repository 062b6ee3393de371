"""Faults at random moments of each phase: signals (SIGINT to the process group, SIGTERM,
SIGKILL) and a full disk (a small tmpfs), each followed by a rerun of the same command.

After every fault: the exit code of that fault, no traceback, no output, no temporary file,
and no tile store unless the run had tiled (a resume needs it). After every rerun: exit 0, the
output byte-identical to an uninterrupted run's, nothing else left (no store, lock or
temporary), and no process of the run's group still alive.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

from pcstream.testing import default_sigint

PHASES = ("plan", "tiling", "processing", "stitching")
# (phase, signal, scheduler): 20 interrupt moments, every phase under each signal, the later
# moments of a phase some milliseconds after its start (MOMENT_S times the moment's number)
INTERRUPTS = [(phase, sig, "sync") for phase in PHASES for sig in ("SIGINT", "SIGTERM", "SIGKILL")] + [
    ("processing", "SIGINT", "sync"), ("processing", "SIGTERM", "sync"), ("tiling", "SIGINT", "sync"),
    ("plan", "SIGTERM", "sync"),
    ("processing", "SIGINT", "local"), ("processing", "SIGTERM", "local"), ("processing", "SIGKILL", "local"),
    ("stitching", "SIGINT", "local")]
MOMENT_S = 0.004
DISK_FULL = ("plan", "tiling", "processing", "processing-late", "stitching")
EXIT = {"SIGINT": 130, "SIGTERM": 143, "SIGKILL": -9}


def command(src: Path, out: Path, scheduler: str) -> list[str]:
    extra = ["--workers", "2", "--threads", "1"] if scheduler == "local" else []
    return [sys.executable, "-m", "pcstream", "denoise", str(src), "-o", str(out), "--method", "sor",
            "--tile-points", "8000", "--memory", "1GiB", "--scheduler", scheduler, "-q", *extra]


def _results(store: Path) -> int:
    return len(list(store.glob("results/tile-*/*.done.json")))


def reached(phase: str, out: Path) -> Callable[[], bool]:
    """Whether the run writing ``out`` (default tile store beside it) is in ``phase``."""
    store = out.parent / f".{out.name}.tiles"
    lock = out.parent / f".{out.name}.lock"
    return {
        "plan": lambda: lock.exists() and not store.exists(),
        "tiling": lambda: (store / "spill.bin").exists(),
        "processing": lambda: _results(store) >= 2,
        "processing-late": lambda: _results(store) >= 12,
        "stitching": lambda: any(p.name.endswith(".partial") for p in out.parent.iterdir()),
    }[phase]


def start(argv: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=default_sigint)


def wait_for(proc: subprocess.Popen[str], condition: Callable[[], bool], timeout: float = 60) -> bool:
    """Poll ``condition`` every millisecond until it holds (True) or the process ends (False)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            return False
        assert time.monotonic() < deadline, "the run never reached the phase"
        time.sleep(0.001)
    return True


def group_alive(pgid: int) -> list[str]:
    """The processes (not zombies) still in process group ``pgid``."""
    alive = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive.append(entry.name)
    return alive


def assert_clean_finish(argv: list[str], out: Path, reference: bytes) -> None:
    proc = start(argv)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    assert out.read_bytes() == reference
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]
    assert group_alive(proc.pid) == []


@pytest.fixture(scope="module")
def scan(adversarial: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bytes]:
    """The input (autzen_trim.laz, 110 000 points) and the bytes of an uninterrupted run's output."""
    d = tmp_path_factory.mktemp("faults")
    src = d / "in.laz"
    src.write_bytes((adversarial.DATA / "las" / "autzen_trim.laz").read_bytes())
    (d / "reference").mkdir()
    out = d / "reference" / "out.laz"
    proc = start(command(src, out, "sync"))
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return src, out.read_bytes()


@pytest.mark.timeout(300)
@pytest.mark.parametrize("moment", range(len(INTERRUPTS)),
                         ids=[f"{i}-{p}-{s}-{c}" for i, (p, s, c) in enumerate(INTERRUPTS)])
def test_an_interrupt_then_a_rerun_gives_the_same_bytes(moment: int, scan: tuple[Path, bytes], tmp_path: Path) -> None:
    phase, sig, scheduler = INTERRUPTS[moment]
    src, reference = scan
    out = tmp_path / "out.laz"
    argv = command(src, out, scheduler)
    proc = start(argv)
    if wait_for(proc, reached(phase, out)):
        time.sleep(MOMENT_S * (moment // len(PHASES)))
        if sig == "SIGTERM":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    if proc.returncode != 0:  # the signal landed (a run that had finished is checked as a rerun is)
        assert proc.returncode == EXIT[sig], err
        assert "Traceback" not in err, err
        left = {p.name for p in tmp_path.iterdir()}
        assert out.name not in left, left
        if sig == "SIGKILL":  # no cleanup can run: the rerun takes over the lock and removes the temporary
            assert all(n in (f".{out.name}.tiles", f".{out.name}.lock", f".{out.name}.tiles.lock")
                       or n.startswith(f".{out.name}.") and n.endswith(".partial") for n in left), left
        else:
            assert left <= {f".{out.name}.tiles"}, left  # only a store to resume; no lock, no temporary
            assert err.strip().splitlines()[-1].startswith(f"pcstream: interrupted ({sig})"), err
        for name in [name for name in left if name.endswith(".tiles")]:
            assert (tmp_path / name / "zarr.json").exists()  # kept only once tiled
        time.sleep(0.2)
        assert group_alive(proc.pid) == []  # the workers went with it
    assert_clean_finish(argv, out, reference)


@pytest.fixture
def small_disk(tmp_path: Path) -> Path:
    """A 64 MiB tmpfs (root only: skipped where it cannot be mounted)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path) -> Path:
    """Take every free byte of ``disk`` with one ballast file (the run writes meanwhile: what
    one allocation cannot take, smaller ones and then single pages do)."""
    ballast = disk / "ballast"
    with open(ballast, "wb", buffering=0) as fh:
        size = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
        while size >= 65536:
            try:
                os.posix_fallocate(fh.fileno(), os.fstat(fh.fileno()).st_size, size)
            except OSError:
                size //= 2
        fh.seek(0, os.SEEK_END)
        try:
            while fh.write(b"\0" * 4096):
                pass
        except OSError:
            pass
    return ballast


@pytest.mark.timeout(300)
@pytest.mark.parametrize("phase", DISK_FULL)
def test_a_full_disk_fails_cleanly_and_a_rerun_gives_the_same_bytes(phase: str, scan: tuple[Path, bytes],
                                                                   small_disk: Path) -> None:
    src, reference = scan
    work = small_disk / "work"
    work.mkdir()
    out = work / "out.laz"
    argv = command(src, out, "sync")
    for _ in range(3):  # a run that ends before the disk fills did not meet the fault: again
        if phase == "plan":
            ballast = fill(small_disk)
            proc = start(argv)
        else:
            proc = start(argv)
            try:
                assert wait_for(proc, reached(phase, out)), "the run ended before the phase"
                ballast = fill(small_disk)
            except BaseException:
                proc.kill()
                proc.communicate()
                raise
        _, err = proc.communicate(timeout=120)
        if proc.returncode != 0:
            break
        ballast.unlink()
        out.unlink()
    assert proc.returncode == 1, err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("pcstream: failed:"), err
    assert "disk full" in lines[0], err
    assert sorted(p.name for p in work.iterdir()) == []  # no output, temporary, lock or tile store
    ballast.unlink()
    assert_clean_finish(argv, out, reference)


@pytest.mark.timeout(300)
def test_a_full_disk_in_a_batch_names_each_file_it_could_not_write(scan: tuple[Path, bytes], small_disk: Path) -> None:
    src, _ = scan
    inputs = src.parent / "batch"
    inputs.mkdir(exist_ok=True)
    for i in range(3):
        (inputs / f"part{i}.laz").write_bytes(src.read_bytes())
    out = small_disk / "out"
    out.mkdir()
    ballast = small_disk / "ballast"
    with open(ballast, "wb", buffering=0) as fh:  # room for one LAS copy (~4 MiB), not three
        os.posix_fallocate(fh.fileno(), 0, os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
                           - 5 * 2**20)
    proc = start([sys.executable, "-m", "pcstream", "convert", str(inputs), "--format", "las", "-o", str(out), "-q"])
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err, err
    failed = [line for line in err.splitlines() if "disk full" in line]
    assert failed and all(f"part" in line and ".las: cannot write: disk full" in line for line in failed), err
    assert not any(p.name.endswith((".partial", ".lock")) for p in out.iterdir())
