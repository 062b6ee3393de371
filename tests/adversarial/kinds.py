"""Bad inputs for the adversarial sweep, each built from a real file, and the commands that read them.

A :class:`Kind` builds one bad (or edge-case) input in a directory and says, per command,
the exit code the contract asks for: 2 for bad input or usage (the default), 1 for a failure
while processing, 0 where the input is valid but unusual (two points, NaN coordinates a
command may keep). ``cases()`` crosses every kind with every command that reads its family:

- ``cloud``: info, convert, denoise, upsample, eval (as the prediction), eval (as the ground truth)
- ``mesh``: eval --gt-mesh
- ``config``: every command's --config
- ``weights``: upsample --weights, train --export (the checkpoint it exports)
- ``usage``: one command line each, bad options or targets

Loaded by path (``tests/adversarial/conftest.py``, ``benchmarks/adversarial.py``).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import struct
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
TRAIN_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_punet.toml"
GOOD_CLOUD = "good.ply"  # a valid cloud every case may read beside the bad one (eval's other side)
PAYLOAD_MARK = "payload-ran"  # a crafted file that runs code creates this file beside itself

Build = Callable[[Path], Path]
CLOUD_COMMANDS = ("info", "convert", "denoise", "upsample", "eval", "eval-gt")


@dataclass(frozen=True)
class Kind:
    """A bad input: ``build(dir) -> path``; ``family`` picks the commands; ``expect`` maps a
    command to its exit code (others: ``default``); ``names`` is what the error line must name
    (default: the built file's name); ``args`` are extra arguments (usage kinds)."""

    name: str
    family: str
    build: Build
    default: int = 2
    expect: dict[str, int] = field(default_factory=dict)
    names: str | None = None
    usage: Callable[[Path, Path, Path], list[str]] | None = None  # family "usage": the command line


def _source(*parts: str) -> Path:
    return DATA.joinpath(*parts)


def _copy(d: Path, src: Path, name: str | None = None) -> Path:
    dst = d / (name or src.name)
    shutil.copyfile(src, dst)
    return dst


def _edit(src: Path, name: str, edit: Callable[[bytearray], bytes | bytearray]) -> Build:
    def build(d: Path) -> Path:
        out = d / name
        out.write_bytes(bytes(edit(bytearray(src.read_bytes()))))
        return out
    return build


def _text(name: str, text: str | bytes) -> Build:
    def build(d: Path) -> Path:
        out = d / name
        out.write_bytes(text.encode() if isinstance(text, str) else text)
        return out
    return build


def _packed(offset: int, fmt: str, *values: int | float) -> Callable[[bytearray], bytearray]:
    def edit(b: bytearray) -> bytearray:
        struct.pack_into(fmt, b, offset, *values)
        return b
    return edit


def _las_count(count: int) -> Callable[[bytearray], bytearray]:
    def edit(b: bytearray) -> bytearray:
        struct.pack_into("<I", b, 107, count & 0xFFFFFFFF)
        if b[25] >= 4:
            struct.pack_into("<Q", b, 247, count)
        return b
    return edit


def _cut(fraction: float) -> Callable[[bytearray], bytearray]:
    return lambda b: b[:int(len(b) * fraction)]


def _ply_ascii(rows: list[str], count: int | None = None, props: str = "xyz", extra: str = "") -> str:
    head = ["ply", "format ascii 1.0", f"element vertex {len(rows) if count is None else count}"]
    head += [f"property double {p}" for p in props] + ([extra] if extra else []) + ["end_header"]
    return "\n".join(head + rows) + "\n"


def _pcd_ascii(rows: list[str], points: int | None = None, fields: str = "x y z", size: str = "4 4 4",
               types: str = "F F F", width: int | None = None, data: str = "ascii") -> str:
    n = len(rows) if points is None else points
    head = ["# .PCD v0.7", "VERSION 0.7", f"FIELDS {fields}", f"SIZE {size}", f"TYPE {types}", "COUNT 1 1 1",
            f"WIDTH {n if width is None else width}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}",
            f"DATA {data}"]
    return "\n".join(head + rows) + "\n"


ROWS = [f"{i * 0.01:.3f} {(i % 7) * 0.02:.3f} {(i % 5) * 0.03:.3f}" for i in range(200)]


def _npy_pickle(d: Path) -> Path:
    """An object array whose unpickling would create PAYLOAD_MARK: loading with pickles runs it."""
    mark = d / PAYLOAD_MARK
    out = d / "pickled.npy"
    np.save(out, np.array([_Payload(str(mark))], dtype=object), allow_pickle=True)
    return out


class _Payload:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Callable[..., object], tuple[str, str]]:
        return (os.system, (f"touch {self.path}",))


def _npy(name: str, array: np.ndarray, edit: Callable[[bytearray], bytes | bytearray] | None = None) -> Build:
    def build(d: Path) -> Path:
        out = d / name
        np.save(out, array)
        if edit is not None:
            out.write_bytes(bytes(edit(bytearray(out.read_bytes()))))
        return out
    return build


def _parquet(name: str, columns: dict[str, np.ndarray], cut: float | None = None) -> Build:
    def build(d: Path) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        out = d / name
        pq.write_table(pa.table(columns), out)
        if cut is not None:
            out.write_bytes(out.read_bytes()[:int(out.stat().st_size * cut)])
        return out
    return build


def _fifo(d: Path) -> Path:
    out = d / "pipe.las"
    os.mkfifo(out)
    return out


def _device(d: Path) -> Path:
    out = d / "zero.las"
    out.symlink_to("/dev/zero")
    return out


def _loop(d: Path) -> Path:
    out = d / "loop.las"
    out.symlink_to(out.name)
    return out


def _directory(d: Path) -> Path:
    out = d / "folder.las"
    out.mkdir()
    return out


def _empty_dir(d: Path) -> Path:
    out = d / "nothing_here"
    out.mkdir()
    (out / "notes.txt").write_text("not a cloud\n")
    return out


def _checkpoint_payload(d: Path) -> Path:
    """A torch file whose unpickling would run ``touch PAYLOAD_MARK`` (refused by weights_only)."""
    import torch

    out = d / "crafted.pt"
    torch.save({"model": _Payload(str(d / PAYLOAD_MARK))}, out)
    return out


def _wrong_state(d: Path) -> Path:
    import torch

    out = d / "wrong_state.pt"
    torch.save({"conv.weight": torch.zeros(3, 3)}, out)
    return out


def _zip_garbage(d: Path) -> Path:
    out = d / "notorch.pt"
    with zipfile.ZipFile(out, "w") as z:
        z.writestr("archive/data.pkl", b"\x80\x04not a pickle")
    return out


def _las(*parts: str) -> Path:
    return _source("las", *parts)


LAS, LAZ = _las("simple.las"), _las("simple.laz")
LAS14 = _las("test1_4.las")
PCD_ASCII, PCD_LZF = _source("scans", "lamppost.pcd"), _source("scans", "noisy_slice_displaced.pcd")
PLY_MESH = _source("meshes", "misc", "bunny.ply")
OFF = _source("meshes", "pugan-test", "fandisk.off")


def _pcd_lzf_corrupt(b: bytearray) -> bytearray:
    start = b.index(b"DATA binary_compressed\n") + len("DATA binary_compressed\n") + 8
    b[start + 40:start + 240] = bytes(range(200))
    return b


def _laz_chunk_table(b: bytearray) -> bytearray:
    offset = struct.unpack_from("<I", b, 96)[0]
    struct.pack_into("<q", b, offset, len(b) * 4)  # the chunk table's offset, past the end
    return b


def _laz_garbage(b: bytearray) -> bytearray:
    offset = struct.unpack_from("<I", b, 96)[0] + 8
    b[offset + 100:offset + 4000] = bytes((i * 37) % 256 for i in range(3900))
    return b


def _with_nan(text_rows: list[str], value: str) -> list[str]:
    return [f"{value} 0 0"] + text_rows[1:]


def _point_kinds() -> list[Kind]:
    ok_keep = {"info": 0, "convert": 0}  # a valid header: info describes it, convert copies the points as they are
    header_only = {"info": 0}  # info reads the header alone: bad point data is for the readers of points
    return [
        # LAS
        Kind("las: empty file", "cloud", _text("empty.las", b"")),
        Kind("las: bad magic", "cloud", _edit(LAS, "magic.las", lambda b: b"LASX" + b[4:])),
        Kind("las: header cut at 100 bytes", "cloud", _edit(LAS, "cut_header.las", lambda b: b[:100])),
        Kind("las: point data cut in half", "cloud", _edit(LAS, "cut_points.las", _cut(0.5))),
        Kind("las: version 1.9", "cloud", _edit(LAS, "version.las", _packed(25, "<B", 9))),
        Kind("las: point format 42", "cloud", _edit(LAS, "format42.las", _packed(104, "<B", 42))),
        Kind("las: point data start past the end", "cloud", _edit(LAS, "offset.las", _packed(96, "<I", 10**8))),
        Kind("las: 2^40 points declared", "cloud", _edit(LAS14, "huge.las", _las_count(2**40))),
        Kind("las: header count smaller than the records", "cloud", _edit(LAS, "short_count.las", _las_count(565))),
        Kind("las: VLR longer than the header", "cloud",
             _edit(LAS14, "vlr.las", _packed(375 + 20, "<H", 60000))),
        Kind("las: scale 0", "cloud", _edit(LAS, "scale0.las", _packed(131, "<ddd", 0.0, 0.0, 0.0))),
        Kind("las: NaN scale", "cloud", _edit(LAS, "scale_nan.las", _packed(131, "<d", float("nan")))),
        Kind("las: compressed flag without LASzip", "cloud",
             _edit(LAS, "flag.las", lambda b: b[:104] + bytes([b[104] | 0x80]) + b[105:])),
        # LAZ
        Kind("laz: compressed data cut in half", "cloud", _edit(LAZ, "cut.laz", _cut(0.5))),
        Kind("laz: chunk table offset past the end", "cloud", _edit(LAZ, "table.laz", _laz_chunk_table)),
        Kind("laz: garbage in the compressed points", "cloud", _edit(LAZ, "garbage.laz", _laz_garbage), expect=header_only),
        Kind("laz: header count smaller than the records", "cloud", _edit(LAZ, "short_count.laz", _las_count(565))),
        Kind("laz: not compressed (a LAS named .laz)", "cloud", lambda d: _copy(d, LAS, "plain.laz"), default=0,
             expect={"upsample": 0}),
        # PLY
        Kind("ply: empty file", "cloud", _text("empty.ply", b"")),
        Kind("ply: bad magic", "cloud", _text("magic.ply", "plx\n" + _ply_ascii(ROWS)[4:])),
        Kind("ply: no end_header", "cloud", _text("noend.ply", _ply_ascii(ROWS).replace("end_header", "end"))),
        Kind("ply: no vertex element", "cloud", _text("novertex.ply", _ply_ascii(ROWS).replace("vertex", "point"))),
        Kind("ply: no z property", "cloud", _text("noz.ply", _ply_ascii([r.rsplit(" ", 1)[0] for r in ROWS], props="xy"))),
        Kind("ply: binary data cut", "cloud", _edit(PLY_MESH, "cut.ply", _cut(0.3))),
        Kind("ply: ascii rows missing", "cloud", _text("fewer.ply", _ply_ascii(ROWS[:50], count=200))),
        Kind("ply: ascii count smaller than the rows", "cloud", _text("short_count.ply", _ply_ascii(ROWS, count=120))),
        Kind("ply: not a number", "cloud", _text("nan_text.ply", _ply_ascii(["1 2 abc"] + ROWS[1:])), expect=header_only),
        Kind("ply: 10^15 vertices declared", "cloud", _text("huge.ply", _ply_ascii(ROWS, count=10**15))),
        Kind("ply: list property on vertices", "cloud",
             _text("list.ply", _ply_ascii(ROWS, extra="property list uchar int idx"))),
        Kind("ply: unknown format", "cloud", _text("format.ply", _ply_ascii(ROWS).replace("ascii 1.0", "utf8 1.0"))),
        # PCD
        Kind("pcd: not a PCD", "cloud", _text("magic.pcd", b"\x00\x01garbage\nDATA ascii\n")),
        Kind("pcd: no DATA line", "cloud", _text("nodata.pcd", _pcd_ascii(ROWS).replace("DATA ascii", ""))),
        Kind("pcd: ascii rows missing", "cloud", _text("fewer.pcd", _pcd_ascii(ROWS[:20], points=200))),
        Kind("pcd: ascii count smaller than the rows", "cloud", _text("short_count.pcd", _pcd_ascii(ROWS, points=150))),
        Kind("pcd: WIDTH x HEIGHT differs from POINTS", "cloud", _text("wh.pcd", _pcd_ascii(ROWS, width=7))),
        Kind("pcd: SIZE 3 floats", "cloud", _text("size.pcd", _pcd_ascii(ROWS, size="3 3 3"))),
        Kind("pcd: LZF data corrupt", "cloud", _edit(PCD_LZF, "lzf.pcd", _pcd_lzf_corrupt), expect=header_only),
        Kind("pcd: LZF data cut", "cloud", _edit(PCD_LZF, "lzf_cut.pcd", _cut(0.6))),
        Kind("pcd: 2^40 points declared", "cloud", _text("huge.pcd", _pcd_ascii(ROWS, points=2**40))),
        # NPY, Parquet, text
        Kind("npy: pickled objects (code)", "cloud", _npy_pickle),
        Kind("npy: (N, 2) array", "cloud", _npy("twocols.npy", np.zeros((50, 2)))),
        Kind("npy: data cut", "cloud", _npy("cut.npy", np.zeros((500, 3)), _cut(0.5))),
        Kind("npy: shape smaller than the data", "cloud",
             _npy("short_count.npy", np.zeros((500, 3)), lambda b: b.replace(b"(500, 3)", b"(100, 3)"))),
        Kind("parquet: file cut", "cloud", _parquet("cut.parquet", {c: np.arange(300.0) for c in "xyz"}, cut=0.6)),
        Kind("parquet: no z column", "cloud", _parquet("noz.parquet", {c: np.arange(300.0) for c in "xy"})),
        Kind("xyz: not numbers", "cloud", _text("words.xyz", "1 2 3\nfour five six\n"), expect=header_only),
        Kind("csv: ragged rows", "cloud", _text("ragged.csv", "x,y,z\n1,2,3\n4,5\n"), expect=header_only),
        Kind("txt: binary garbage", "cloud", _text("garbage.txt", bytes(range(256)) * 8)),
        # whatever the format
        Kind("no such file", "cloud", lambda d: d / "missing.las"),
        Kind("a directory named .las", "cloud", _directory),
        Kind("a directory holding no clouds", "cloud", _empty_dir, names="nothing_here",
             expect={"info": 2, "eval": 2, "eval-gt": 2}),
        Kind("unknown extension", "cloud", lambda d: _copy(d, LAS, "scan.foo")),
        Kind("PLY content named .las", "cloud", lambda d: _copy(d, PLY_MESH, "bunny.las")),
        Kind("a FIFO named .las", "cloud", _fifo),
        Kind("/dev/zero linked as .las", "cloud", _device),
        Kind("a symlink loop", "cloud", _loop),
        Kind("NaN coordinates", "cloud", _text("nan.ply", _ply_ascii(_with_nan(ROWS, "nan"))), expect=ok_keep),
        Kind("infinite coordinates", "cloud", _text("inf.ply", _ply_ascii(_with_nan(ROWS, "inf"))), expect=ok_keep),
        # valid but unusual: every command finishes
        Kind("one point", "cloud", _text("one.ply", _ply_ascii(ROWS[:1])), default=0, expect={"eval": 0, "eval-gt": 0}),
        Kind("two points", "cloud", _text("two.ply", _ply_ascii(["0 0 0", "1 1 1"])), default=0),
        Kind("two points 10^6 apart", "cloud", _text("far.ply", _ply_ascii(["0 0 0", "1000000 0 0"])), default=0),
        Kind("three collinear points", "cloud", _text("line.ply", _ply_ascii(["0 0 0", "1 0 0", "2 0 0"])), default=0),
        Kind("100 identical points", "cloud", _text("same.ply", _ply_ascii(["1 2 3"] * 100)), default=0),
        Kind("coordinates spanning 1e298", "cloud", _text("big.ply", _ply_ascii([f"{1e300 * (1 + i / 1000)} 0 0"
                                                                                 for i in range(30)])),
             expect=ok_keep),
    ]


def _mesh_kinds() -> list[Kind]:
    return [
        Kind("mesh: empty OFF", "mesh", _text("empty.off", b"")),
        Kind("mesh: OFF counts beyond the data", "mesh", _edit(OFF, "cut.off", _cut(1 / 3))),
        Kind("mesh: OFF face index out of range", "mesh",
             _text("index.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")),
        Kind("mesh: OBJ face index out of range", "mesh", _text("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")),
        Kind("mesh: STL cut", "mesh", _text("cut.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0")),
        Kind("mesh: PLY without faces", "mesh", _text("nofaces.ply", _ply_ascii(ROWS))),
        Kind("mesh: NaN vertex", "mesh", _text("nan.off", "OFF\n3 1 0\nnan 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")),
        Kind("mesh: unknown extension", "mesh", _text("mesh.gltf", "{}")),
    ]


def _config_kinds() -> list[Kind]:
    run_only = {"info": 0, "convert": 0, "eval": 0}  # a [run] table is read by run, denoise and upsample alone
    return [
        Kind("config: not TOML", "config", _text("bad.toml", "memory = \n")),
        Kind("config: binary garbage", "config", _text("garbage.toml", bytes(range(256)))),
        Kind("config: unknown option", "config", _text("unknown.toml", "bogus = 1\n")),
        Kind("config: unknown table", "config", _text("table.toml", "[runn]\nmemory = '1GiB'\n")),
        Kind("config: quiet = 'yes'", "config", _text("quiet.toml", "quiet = 'yes'\n")),
        Kind("config: verbose = 'x'", "config", _text("verbose.toml", "verbose = 'x'\n")),
        Kind("config: [run] scheduler = 5", "config", _text("sched.toml", "[run]\nscheduler = 5\n[train]\nx=1\n"), expect=run_only),
        Kind("config: [run] memory = [1, 2]", "config", _text("mem.toml", "[run]\nmemory = [1, 2]\n"), expect=run_only),
        Kind("config: [run] stage_options = 3", "config", _text("so.toml", "[run]\nstage_options = 3\n"), expect=run_only),
        Kind("config: [run] dedup_tolerance = 'big'", "config", _text("dedup.toml", "[run]\ndedup_tolerance = 'big'\n"), expect=run_only),
        Kind("config: a directory", "config", lambda d: (d / "conf.d").mkdir() or d / "conf.d"),
        Kind("config: no such file", "config", lambda d: d / "absent.toml"),
    ]


def _weights_kinds() -> list[Kind]:
    return [
        Kind("weights: a pickle that runs code", "weights", _checkpoint_payload),
        Kind("weights: /etc/passwd", "weights", lambda d: _copy(d, Path("/etc/passwd"), "passwd.pt")),
        Kind("weights: empty file", "weights", _text("empty.pt", b"")),
        Kind("weights: zip without a torch pickle", "weights", _zip_garbage),
        Kind("weights: another model's state dict", "weights", _wrong_state),
        Kind("weights: cut in half", "weights", lambda d: _edit(_wrong_state(d), "cut.pt", _cut(0.5))(d)),
        Kind("weights: a directory", "weights", lambda d: (d / "weights.pt").mkdir() or d / "weights.pt"),
    ]


def _in_dir(name: str, content: Build | None = None) -> Build:
    """A directory ``name`` (holding what ``content`` builds in it): what a usage kind names."""
    def build(d: Path) -> Path:
        out = d / name
        out.mkdir()
        if content is not None:
            content(out)
        return out
    return build


def _usage_kinds() -> list[Kind]:
    las = lambda d: _copy(d, LAS, "scan.las")  # noqa: E731 - a builder
    engine = ["-q", "--scheduler", "sync"]
    return [
        Kind("usage: --restart on a tile store that holds the input", "usage", _in_dir("d", las), names="d",
             usage=lambda bad, good, out: ["denoise", str(bad / "scan.las"), "-o", str(out / "o.las"),
                                           "--tile-store", str(bad), "--restart", *engine]),
        Kind("usage: --tile-store names a file", "usage", las, usage=lambda bad, good, out: [
            "denoise", str(good), "-o", str(out / "o.ply"), "--tile-store", str(bad), *engine]),
        Kind("usage: -o names an existing directory", "usage", _in_dir("taken"), usage=lambda bad, good, out: [
            "denoise", str(good), "-o", str(bad), *engine]),
        Kind("usage: -o is the input", "usage", las, usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(bad), *engine]),
        Kind("usage: -o under a missing directory", "usage", lambda d: d / "absent" / "o.ply", names="absent",
             usage=lambda bad, good, out: ["denoise", str(good), "-o", str(bad), *engine]),
        Kind("usage: --report under a file", "usage", las, usage=lambda bad, good, out: [
            "denoise", str(good), "-o", str(out / "o.ply"), "--report", str(bad / "r.json"), *engine]),
        Kind("usage: --report is the input", "usage", las, usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(out / "o.las"), "--report", str(bad), *engine]),
        Kind("usage: --explain names an existing file", "usage", las, usage=lambda bad, good, out: [
            "denoise", str(good), "-o", str(out / "o.ply"), "--explain", str(bad), *engine]),
        Kind("usage: --scores names a directory", "usage", _in_dir("scores.npy"), usage=lambda bad, good, out: [
            "denoise", str(good), "-o", str(out / "o.ply"), "--scores", str(bad), *engine]),
        Kind("usage: --log-file is the input", "usage", las, usage=lambda bad, good, out: [
            "convert", str(bad), "-o", str(out / "o.ply"), "--log-file", str(bad)]),
        Kind("usage: --log-file names a directory", "usage", _in_dir("logs"), usage=lambda bad, good, out: [
            "info", str(good), "--log-file", str(bad)]),
        Kind("usage: eval --per-point is the prediction", "usage", las, usage=lambda bad, good, out: [
            "eval", str(bad), "--gt-points", str(good), "--per-point", str(bad)]),
        Kind("usage: eval --per-point is the ground truth", "usage", las, usage=lambda bad, good, out: [
            "eval", str(good), "--gt-points", str(bad), "--per-point", str(bad)]),
        Kind("usage: convert -o is the input", "usage", las, usage=lambda bad, good, out: [
            "convert", str(bad), "-o", str(bad)]),
        Kind("usage: --memory 0", "usage", las, names="memory", usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(out / "o.las"), "--memory", "0", *engine]),
        Kind("usage: --memory lots", "usage", las, names="memory", usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(out / "o.las"), "--memory", "lots", *engine]),
        Kind("usage: --memory too small for a tile", "usage", las, names="memory", usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(out / "o.las"), "--memory", "64MiB", *engine]),
        Kind("usage: --tile-points 0", "usage", las, names="tile_points", usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(out / "o.las"), "--tile-points", "0", *engine]),
        Kind("usage: --stage-option of a stage not run", "usage", las, names="stage_options",
             usage=lambda bad, good, out: ["denoise", str(bad), "-o", str(out / "o.las"),
                                           "--stage-option", "punet.ratio=2", *engine]),
        Kind("usage: upsample --ratio 0.5", "usage", las, names="ratio", usage=lambda bad, good, out: [
            "upsample", str(bad), "-o", str(out / "o.las"), "--ratio", "0.5", *engine]),
        Kind("usage: upsample --weights missing", "usage", lambda d: d / "none.pt", names="weights",
             usage=lambda bad, good, out: ["upsample", str(good), "-o", str(out / "o.ply"), "--weights", str(bad),
                                           *engine]),
        Kind("usage: --scheduler nowhere", "usage", las, names="scheduler", usage=lambda bad, good, out: [
            "denoise", str(bad), "-o", str(out / "o.las"), "--scheduler", "nowhere"]),
        Kind("usage: --scheduler tcp:// nobody listens on", "usage", las, names="127.0.0.1:9",
             usage=lambda bad, good, out: ["denoise", str(bad), "-o", str(out / "o.las"), "--scheduler",
                                           "tcp://127.0.0.1:9", "-q"]),
        Kind("usage: batch convert into a missing directory", "usage", lambda d: d / "nowhere", names="nowhere",
             usage=lambda bad, good, out: ["convert", str(good), str(good), "--format", "laz", "-o", str(bad)]),
        Kind("usage: batch convert --format unknown", "usage", las, names="foo", usage=lambda bad, good, out: [
            "convert", str(bad), str(good), "--format", "foo", "-o", str(out)]),
    ]


@dataclass(frozen=True)
class Case:
    """One command line over one kind: ``argv`` (with ``{bad}``, ``{good}``, ``{out}`` filled in
    by :func:`argv_for`), the exit code expected and what the error line must name."""

    kind: Kind
    command: str

    @property
    def expected(self) -> int:
        return self.kind.expect.get(self.command, self.kind.default)

    @property
    def id(self) -> str:
        return f"{self.kind.name} | {self.command}"


ENGINE = ("-q", "--scheduler", "sync", "--memory", "1GiB")


def argv_for(case: Case, bad: Path, good: Path, out: Path) -> list[str]:
    """The command line of ``case`` reading ``bad`` (``good``: a valid cloud; ``out``: the output directory)."""
    c, family = case.command, case.kind.family
    if family == "cloud":
        return {"info": ["info", str(bad)],
                "convert": ["convert", str(bad), "-o", str(out / "out.ply"), "-q"],
                "denoise": ["denoise", str(bad), "-o", str(out / "out.ply"), *ENGINE],
                "upsample": ["upsample", str(bad), "-o", str(out / "out.ply"), *ENGINE],
                "eval": ["eval", str(bad), "--gt-points", str(good)],
                "eval-gt": ["eval", str(good), "--gt-points", str(bad)]}[c]
    if family == "mesh":
        return ["eval", str(good), "--gt-mesh", str(bad)]
    if family == "weights":
        if c == "upsample":
            return ["upsample", str(good), "-o", str(out / "out.ply"), "--weights", str(bad), *ENGINE]
        return ["train", "--config", str(bad.parent / "train.toml"), "--export"]
    if family == "usage":
        assert case.kind.usage is not None
        return case.kind.usage(bad, good, out)
    if family == "config":
        return {"info": ["info", str(good), "--config", str(bad)],
                "convert": ["convert", str(good), "-o", str(out / "out.ply"), "--config", str(bad)],
                "denoise": ["denoise", str(good), "-o", str(out / "out.ply"), "--config", str(bad), *ENGINE],
                "eval": ["eval", str(good), "--gt-points", str(good), "--config", str(bad)],
                "train": ["train", "--config", str(bad)]}[c]
    raise ValueError(family)


COMMANDS = {"cloud": CLOUD_COMMANDS, "mesh": ("eval",), "config": ("info", "convert", "denoise", "eval", "train"),
            "weights": ("upsample", "train")}


def kinds() -> list[Kind]:
    return _point_kinds() + _mesh_kinds() + _config_kinds() + _weights_kinds() + _usage_kinds()


def _commands(kind: Kind) -> tuple[str, ...]:
    if kind.usage is not None:
        return (kind.usage(Path("."), Path("."), Path("."))[0],)  # the subcommand it runs
    return COMMANDS[kind.family]


def cases() -> list[Case]:
    return [Case(kind, command) for kind in kinds() for command in _commands(kind)]


def prepare(d: Path, kind: Kind) -> tuple[Path, Path]:
    """Build ``kind`` and the valid cloud in ``d``; for a weights kind, also the training
    config whose checkpoint is the bad file. Returns (bad, good)."""
    good = d / GOOD_CLOUD
    good.write_text(_ply_ascii(ROWS))
    bad = kind.build(d)
    if kind.family == "weights":
        (d / "train.toml").write_text(TRAIN_CONFIG.read_text().replace(
            'out_dir = "', 'out_dir = "ckpt" #').replace('weights_dir = "', 'weights_dir = "w" #').replace(
            'log_csv = "', 'log_csv = "log.csv" #'))
        (d / "ckpt").mkdir()
        if bad.is_file():
            (d / "ckpt" / "checkpoint.pt").symlink_to(bad)
    return bad, good


def snapshot(directory: Path) -> dict[str, str]:
    """Every entry under ``directory`` (hidden ones too): a file's SHA-256, a link's target, 'dir'."""
    out: dict[str, str] = {}
    for root, dirs, files in os.walk(directory):
        for name in dirs + files:
            path = Path(root) / name
            key = str(path.relative_to(directory))
            if path.is_symlink():
                out[key] = f"-> {os.readlink(path)}"
            elif path.is_dir():
                out[key] = "dir"
            elif path.is_file():
                out[key] = hashlib.sha256(path.read_bytes()).hexdigest()
            else:
                out[key] = "special"
    return out


def contract_problems(case: Case, code: int, err: str, bad: Path, before: dict[str, str], after: dict[str, str],
                      left: list[str]) -> list[str]:
    """What in one run broke the contract (empty: it held). ``before``/``after``: snapshots of
    the input directory; ``left``: what the output directory holds afterwards."""
    problems = []
    lines = [line for line in err.splitlines() if line.strip()]
    if code != case.expected:
        problems.append(f"exit {code}, expected {case.expected}")
    if "Traceback" in err:
        problems.append("a traceback")
    if after != before:
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
        problems.append(f"the inputs changed: {changed}")
    needle = "checkpoint" if case.kind.family == "weights" and case.command == "train" else case.kind.names or bad.name
    if code:
        if len(lines) != 1:
            problems.append(f"{len(lines)} lines on stderr, not 1")
        if not lines or not lines[-1].startswith("pcstream: error:" if code == 2 else "pcstream: failed:"):
            problems.append("no 'pcstream: error/failed' line")
        elif needle not in lines[-1]:
            problems.append(f"the error does not name {needle}")
        if left:
            problems.append(f"left in the output directory: {left}")
    elif not set(left) <= {"out.ply"}:
        problems.append(f"left in the output directory: {left}")
    return problems
