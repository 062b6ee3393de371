"""The resume fingerprint: what a tile store was built from, and whether a rerun may reuse it.

The fingerprint holds every input (path, size, mtime, a hash of its first 64 KiB, which
covers the header), the options that change tiles or results, the pcstream version and,
when a stage needs model weights, their hash. A store with another fingerprint is refused
naming what changed, unless ``restart``.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import zarr

from pcstream import __version__
from pcstream.errors import InputError
from pcstream.tiling.location import Location
from pcstream.tiling.store import STORE_MARKER, is_store, remove_store, strangers

__all__ = ["fingerprint", "fingerprint_key", "changes", "open_for_resume", "default_store", "WEIGHTS_DIR"]

HEADER_BYTES = 65_536
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "upsample" / "weights"


def _file_hash(path: Path, limit: int | None = None) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        if limit is not None:
            digest.update(fh.read(limit))
        else:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _weights(stages: tuple[str, ...], stage_options: dict[str, Any]) -> dict[str, str]:
    """Hashes of the model weights the stages will load (punet: its option or the shipped files)."""
    if "punet" not in stages:
        return {}
    given = stage_options.get("punet", {}).get("weights")
    files = [Path(given)] if given else sorted(p for p in WEIGHTS_DIR.glob("*") if p.suffix in (".pt", ".json"))
    return {str(p): _file_hash(p) for p in files if p.is_file()}


def fingerprint(paths: list[str], options: Any) -> dict[str, Any]:
    """The JSON-able fingerprint of a run over ``paths`` with ``options`` (a RunOptions)."""
    inputs = []
    for path in paths:
        p = Path(path).resolve()
        stat = p.stat()
        inputs.append({"path": str(p), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
                       "header_sha256": _file_hash(p, HEADER_BYTES)})
    stage_options = {k: dict(v) for k, v in options.stage_options.items()}
    return {"inputs": inputs, "options": options.fingerprinted(), "version": __version__,
            "weights": _weights(options.stages, stage_options)}


def fingerprint_key(fp: dict[str, Any]) -> str:
    """A short content hash of ``fp`` (task keys and resume markers derive from it)."""
    return hashlib.sha256(repr(sorted(_flatten(fp).items())).encode()).hexdigest()[:16]


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list):
        out = {f"{prefix}.length": len(value)}
        for i, v in enumerate(value):
            out.update(_flatten(v, f"{prefix}[{i}]"))
        return out
    return {prefix: value}


def changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human-readable differences between two fingerprints (``key: old -> new``), the derived
    tile grid last."""
    a, b = _flatten(old), _flatten(new)
    return [f"{k}: {a.get(k, '(absent)')!r} -> {b.get(k, '(absent)')!r}"
            for k in sorted(set(a) | set(b), key=lambda k: (k.startswith("grid"), k)) if a.get(k) != b.get(k)]


def default_store(dst: Path) -> Path:
    """The tile store used when none is given: a hidden directory beside the output."""
    return dst.parent / f".{dst.name}.tiles"


def open_for_resume(store: Location, fp: dict[str, Any], *, restart: bool) -> bool:
    """True when ``store`` is a fully tiled store of this fingerprint (resume it).

    A store of another fingerprint is refused (:class:`InputError` naming what changed)
    unless ``restart``, which discards it. A path that is not a tile store (no marker) is
    refused, ``restart`` or not, and never deleted; an empty directory is used as it is.
    """
    if not store.exists():
        return False
    if not is_store(store):
        if (store.local is None or store.local.is_dir()) and not store.names():
            return False
        raise InputError(f"{store}: exists and is not a pcstream tile store (it has no {STORE_MARKER}); "
                         "nothing was deleted: choose another tile_store (--tile-store) or remove it yourself")
    if restart:
        _refuse_strangers(store)
        remove_store(store)
        return False
    try:
        attrs: dict[str, Any] = dict(zarr.open_group(store.zarr_store(read_only=True), mode="r").attrs)
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise InputError(f"{store}: exists and is not a pcstream tile store; remove it or choose "
                         f"another tile_store") from exc
    if "fingerprint" not in attrs:
        raise InputError(f"{store}: exists and is not a pcstream tile store; remove it or choose another tile_store")
    diff = changes(attrs["fingerprint"], fp)
    if diff and all(d.startswith("grid") for d in diff):
        diff.insert(0, "the tile plan (it follows memory, workers, threads, the scheduler and the cores)")
    if diff:
        raise InputError(f"{store}: the tile store was made by another run; changed: {'; '.join(diff[:5])}"
                         f"{' ...' if len(diff) > 5 else ''}. Use restart=True (--restart) to discard it")
    if not attrs.get("tiled"):
        _refuse_strangers(store)  # tiling rebuilds it, which removes what is the store's
    return bool(attrs.get("tiled"))


def _refuse_strangers(store: Location) -> None:
    """:class:`InputError` when ``store``, about to be removed or rebuilt, holds files that are not its own."""
    others = strangers(store)
    if others:
        raise InputError(f"{store}: the tile store also holds files that are not its own "
                         f"({', '.join(others[:5])}{' ...' if len(others) > 5 else ''}); nothing was deleted: "
                         "move them out, or choose another tile_store (--tile-store)")
