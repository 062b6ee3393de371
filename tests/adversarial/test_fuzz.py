"""Fuzzing the readers: real files of every format, their headers truncated, flipped and
overwritten at random (hypothesis, seeded), each read to the end under a time limit.

The contract: a clean error (a :class:`PcstreamError` naming the file) or a complete read,
never a hang, a crash or another exception. ``FUZZ_EXAMPLES`` mutated files per format.
"""
from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType, ModuleType

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from pcstream.errors import PcstreamError
from pcstream.io import open_reader

FUZZ_EXAMPLES = 2000
TIME_LIMIT_S = 10
# (kind of edit, position, value): positions fall in the first HEADER_BYTES (the header) three
# times in four, anywhere in the file otherwise
OPS = ("truncate", "flip", "int32", "int64", "digit", "delete", "insert")
EXTREMES = (0, 1, 0x7F, 0xFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 2**40, 2**63 - 1)
HEADER_BYTES = 400


class Hang(Exception):
    """A read ran past the time limit."""


@contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    def expire(signum: int, frame: FrameType | None) -> None:
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def mutate(data: bytes, edits: list[tuple[str, int, int, bool]]) -> bytes:
    """``data`` after each (op, position, value, in_header) edit in turn."""
    b = bytearray(data)
    for op, position, value, in_header in edits:
        if not b:
            break
        span = min(len(b), HEADER_BYTES) if in_header else len(b)
        at = position % span
        if op == "truncate":
            del b[at:]
        elif op == "flip":
            b[at] ^= (value % 255) + 1
        elif op in ("int32", "int64"):
            width = 4 if op == "int32" else 8
            raw = EXTREMES[value % len(EXTREMES)].to_bytes(8, "little")[:width]
            b[at:at + width] = raw
        elif op == "digit":  # text headers: a count's digit changed, or a digit added
            digits = [i for i in range(span) if chr(b[i]).isdigit()]
            if digits:
                i = digits[value % len(digits)]
                b[i:i + 1] = str(value % 10).encode() * (1 + value % 3)
        elif op == "delete":
            del b[at:at + 1 + value % 16]
        else:
            b[at:at] = bytes([value % 256]) * (1 + value % 16)
    return bytes(b)


EDITS = st.lists(st.tuples(st.sampled_from(OPS), st.integers(0, 2**31), st.integers(0, 2**31),
                           st.integers(0, 3).map(lambda n: n > 0)), min_size=1, max_size=4)


def read_to_the_end(path: Path) -> int:
    """Every chunk's coordinates and attributes decoded; the points read."""
    with open_reader(path) as reader:
        count = 0
        for chunk in reader.chunks(4096):
            for values in chunk.attrs.values():
                np.asarray(values)
            count += len(chunk)
        if count != reader.count:
            raise AssertionError(f"read {count} points, the header says {reader.count}")
    return count


def _ply_binary(d: Path, shared: Callable[..., Path]) -> Path:
    from pcstream.convert import convert

    return convert(shared("las", "simple.las"), d / "simple.ply").output


def _pcd_binary(d: Path, shared: Callable[..., Path]) -> Path:
    from pcstream.convert import convert

    return convert(shared("scans", "lamppost.pcd"), d / "lamppost_binary.pcd").output


def _npy(d: Path, shared: Callable[..., Path]) -> Path:
    from pcstream.convert import convert

    return convert(shared("las", "simple.las"), d / "simple.npy").output


def _ply_ascii(d: Path, shared: Callable[..., Path]) -> Path:
    rows = "".join(f"{i * 0.5} {i % 3} {i % 7} {i % 256}\n" for i in range(300))
    path = d / "ascii.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 300\nproperty float x\nproperty float y\n"
                    f"property float z\nproperty uchar intensity\nend_header\n{rows}")
    return path


def _xyz(d: Path, shared: Callable[..., Path]) -> Path:
    path = d / "points.xyz"
    path.write_text("".join(f"{i * 0.25} {i % 5} {i % 11}\n" for i in range(300)))
    return path


SOURCES: dict[str, Callable[[Path, Callable[..., Path]], Path]] = {
    "las": lambda d, shared: shared("las", "simple.las"),
    "las 1.4": lambda d, shared: shared("las", "test1_4.las"),
    "laz": lambda d, shared: shared("las", "simple.laz"),
    "laz 1.4": lambda d, shared: shared("las", "1_4_w_evlr.laz"),
    "ply binary": _ply_binary,
    "ply ascii": _ply_ascii,
    "pcd ascii": lambda d, shared: shared("scans", "lamppost.pcd"),
    "pcd binary": _pcd_binary,
    "pcd binary_compressed": lambda d, shared: shared("scans", "noisy_slice_displaced.pcd"),
    "npy": _npy,
    "xyz": _xyz,
}


@pytest.mark.timeout(900)
@pytest.mark.parametrize("fmt", list(SOURCES))
def test_mutated_files_read_cleanly_or_fail_cleanly(fmt: str, adversarial: ModuleType, shared: Callable[..., Path],
                                                     tmp_path_factory: pytest.TempPathFactory) -> None:
    work = tmp_path_factory.mktemp("fuzz")
    source = SOURCES[fmt](work, shared)
    original = source.read_bytes()
    target = work / f"mutated{source.suffix}"
    outcomes = {"read": 0, "refused": 0}

    @seed(20261221)
    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck))
    @given(EDITS)
    def check(edits: list[tuple[str, int, int, bool]]) -> None:
        target.write_bytes(mutate(original, edits))
        with time_limit(TIME_LIMIT_S):
            try:
                read_to_the_end(target)
                outcomes["read"] += 1
            except PcstreamError as error:
                assert str(target) in str(error), error
                outcomes["refused"] += 1

    check()
    assert outcomes["read"] + outcomes["refused"] >= FUZZ_EXAMPLES and outcomes["refused"] > 0, outcomes
