"""LAS headers: carried over from a LAS/LAZ source exactly, or built for a new one.

A :class:`LasTemplate` holds a source file's bytes before its point data (public header
block, VLRs, padding) and the EVLRs a copy keeps, verbatim. :func:`encode_las_meta` turns it
into one ASCII string that other formats embed as ``pcstream_las`` and
:func:`decode_las_meta` turns back, so LAS → PLY → LAS restores header fields and VLR bytes
exactly. :func:`template_layout` builds from it what :class:`laspy.LasWriter` needs, with the
records describing the source's compressed / COPC layout dropped (laspy writes a fresh
LASzip VLR), and the :class:`HeaderFixes` laspy cannot write itself, which
:func:`fix_header` patches into the written file's header block.

A source with no LAS header gets :func:`new_layout`: LAS 1.4, point format 6 (7 with colour,
8 with colour and NIR), a scale from :func:`choose_quantisation` that keeps the source's
precision, its CRS as a WKT VLR, and every attribute with no standard dimension as extra bytes.
"""
from __future__ import annotations

import base64
import functools
import io
import logging
import struct
import zlib
from collections.abc import Mapping
from typing import BinaryIO, NamedTuple

import laspy
import numpy as np
from laspy.vlrs.known import vlr_factory
from laspy.vlrs.vlrlist import VLRList

from pcstream._typing import FloatArray

__all__ = ["LasTemplate", "HeaderFixes", "LasLayout", "encode_las_meta", "decode_las_meta", "read_template",
           "template_layout", "fix_header", "parse_records", "typed_records", "merge_extra_bytes_vlrs", "describe",
           "crs_summary", "Quantisation", "choose_quantisation", "new_layout", "add_extra_dims", "DROPPED_RECORDS",
           "LAS_VERSIONS"]

log = logging.getLogger("pcstream")

# (user id, record id) of records that describe a layout a copy no longer has
DROPPED_RECORDS = frozenset({("copc", 1), ("copc", 1000), ("laszip encoded", 22204)})
LAS_VERSIONS = ("1.0", "1.1", "1.2", "1.3", "1.4")
_EXTRA_BYTES = ("LASF_Spec", 4)
_WAVEFORM_PACKETS = ("LASF_Spec", 65535)
_VLR_HEAD = struct.Struct("<H16sHH32s")
_EVLR_HEAD = struct.Struct("<H16sHQ32s")
_PREFIX = "pcslas1:"
_MAX_META_BYTES = 1 << 28
_UINT32_MAX = 2**32 - 1
_INT32_MAX = 2**31 - 1
_FINEST_SCALE = 1e-12


class LasTemplate(NamedTuple):
    """``head``: the source's bytes before its point data; ``evlrs``: kept EVLRs, verbatim."""

    head: bytes
    evlrs: bytes


class HeaderFixes(NamedTuple):
    """Header fields laspy cannot write: patched into the file after :class:`laspy.LasWriter` closes.

    ``legacy_counts``: keep the 32-bit legacy counts of a LAS 1.4 file in step with the 64-bit
    ones (the source did; laspy writes zeros). ``blank_date``: the source had no creation date
    (laspy writes today's). ``minor_version``: the minor version to restore (LAS 1.0 is written
    as 1.1, whose layout is the same). ``waveform_evlr``: index among the kept EVLRs of the
    internal waveform data packets, whose file offset the header points to.
    """

    legacy_counts: bool = False
    blank_date: bool = False
    minor_version: int | None = None
    waveform_evlr: int | None = None


class LasLayout(NamedTuple):
    """What a LAS writer writes: the header to hand to laspy, the EVLRs, the fixes."""

    header: laspy.LasHeader
    evlrs: list[laspy.VLR]
    fixes: HeaderFixes


def encode_las_meta(template: LasTemplate) -> str:
    """``template`` as one ASCII line (no spaces): base64 of zlib-compressed bytes."""
    payload = struct.pack("<Q", len(template.head)) + template.head + template.evlrs
    return _PREFIX + base64.b64encode(zlib.compress(payload, 9)).decode("ascii")


def decode_las_meta(text: str) -> LasTemplate:
    """The :class:`LasTemplate` :func:`encode_las_meta` wrote; ``ValueError`` when malformed."""
    if not isinstance(text, str) or not text.startswith(_PREFIX):
        raise ValueError(f"pcstream_las: expected a string starting with {_PREFIX!r}")
    try:
        packed = base64.b64decode(text[len(_PREFIX):].strip(), validate=True)
        inflater = zlib.decompressobj()
        payload = inflater.decompress(packed, _MAX_META_BYTES)
    except (ValueError, zlib.error) as exc:
        raise ValueError(f"pcstream_las: not valid base64 / zlib data ({exc})") from None
    if inflater.unconsumed_tail or not inflater.eof or len(payload) < 8:
        raise ValueError("pcstream_las: truncated or oversized data")
    (head_size,) = struct.unpack_from("<Q", payload)
    template = LasTemplate(payload[8:8 + head_size], payload[8 + head_size:])
    if len(template.head) != head_size:
        raise ValueError("pcstream_las: truncated header bytes")
    template_layout(template)  # validates the header and every record
    return template


def read_template(source: BinaryIO, header: laspy.LasHeader) -> LasTemplate:
    """The template of an open LAS file whose ``header`` laspy parsed; ``ValueError`` when its
    EVLRs run past the end of the file. COPC's hierarchy EVLR is skipped unread."""
    source.seek(0, io.SEEK_END)
    size = source.tell()
    source.seek(0)
    head = source.read(header.offset_to_point_data)
    kept = []
    if header.version.minor >= 4 and header.number_of_evlrs:
        pos = header.start_of_first_evlr
        for index in range(header.number_of_evlrs):
            if not 0 <= pos <= size:
                raise ValueError(f"EVLR {index} starts at byte {pos}, outside the file's {size} bytes")
            source.seek(pos)
            raw = source.read(_EVLR_HEAD.size)
            if len(raw) < _EVLR_HEAD.size:
                raise ValueError(f"EVLR {index} starts past the end of the file")
            _, user, record_id, length, _ = _EVLR_HEAD.unpack(raw)
            end = pos + _EVLR_HEAD.size + length
            if end > size:
                raise ValueError(f"EVLR {index} ({_c_string(user)!r}, {record_id}) runs past the end of the file")
            if (_c_string(user), record_id) not in DROPPED_RECORDS:
                kept.append(raw + source.read(length))
            pos = end
    return LasTemplate(head, b"".join(kept))


def template_layout(template: LasTemplate, *, version: str | None = None) -> LasLayout:
    """The header, EVLRs and fixes that reproduce ``template`` (upgraded to ``version`` when
    given: only upgrades, and the point format stays); ``ValueError`` when malformed."""
    try:
        header = laspy.LasHeader.read_from(io.BytesIO(template.head))
    except (laspy.errors.LaspyException, struct.error, ValueError, IndexError, OverflowError) as exc:
        raise ValueError(f"bad LAS header: {exc}") from None
    header_size, _, vlr_count = struct.unpack_from("<HII", template.head, 94)
    vlrs = parse_records(template.head[header_size:], vlr_count, extended=False)
    evlrs = parse_records(template.evlrs, _count_records(template.evlrs), extended=True)
    merge_extra_bytes_vlrs(header)
    header.vlrs = [v for v in vlrs if (v.user_id, v.record_id) not in DROPPED_RECORDS]
    header.vlrs.extract("ExtraBytesVlr")  # laspy's regenerated copy: the verbatim VLRs stay
    legacy = header.version.minor < 4 or struct.unpack_from("<I", template.head, 107)[0] > 0
    minor = _set_version(header, version)
    waveform = [i for i, v in enumerate(evlrs) if (v.user_id, v.record_id) == _WAVEFORM_PACKETS]
    fixes = HeaderFixes(legacy_counts=legacy, blank_date=header.creation_date is None,
                        minor_version=0 if minor == 0 else None,
                        waveform_evlr=waveform[0] if waveform and header.global_encoding.waveform_data_packets_internal else None)
    return LasLayout(header, evlrs, fixes)


def _set_version(header: laspy.LasHeader, version: str | None) -> int:
    """Upgrade ``header`` to ``version``; LAS 1.0 becomes 1.1 (same layout, laspy lacks 1.0).
    Returns the minor version the file must finally say."""
    minor = header.version.minor
    if version is not None:
        target = laspy.header.Version.from_str(version)
        if target < header.version:
            raise ValueError(f"las_version {version} is older than the source's {header.version}; only upgrades")
        minor = target.minor
    try:
        header.version = laspy.header.Version(1, max(minor, 1))
    except laspy.errors.LaspyException as exc:
        raise ValueError(str(exc)) from None
    return minor


def fix_header(block: bytes, fixes: HeaderFixes, *, point_count: int, by_return: list[int],
               evlr_offsets: list[int]) -> bytes:
    """``block``: the public header block laspy wrote, with ``fixes`` applied. ``by_return``:
    counts of returns 1–5 (or more); ``evlr_offsets``: file offset of each EVLR written."""
    out = bytearray(block)
    if fixes.legacy_counts and out[25] >= 4:
        fits = point_count <= _UINT32_MAX and all(c <= _UINT32_MAX for c in by_return[:5])
        counts = [point_count, *by_return[:5]] if fits else [0] * 6
        struct.pack_into("<6I", out, 107, *counts)
    if fixes.blank_date:
        struct.pack_into("<HH", out, 90, 0, 0)
    if fixes.minor_version is not None:
        out[25] = fixes.minor_version
    if fixes.waveform_evlr is not None:
        struct.pack_into("<Q", out, 227, evlr_offsets[fixes.waveform_evlr])
    return bytes(out)


def describe(header: laspy.LasHeader, template: LasTemplate) -> dict[str, object]:
    """``CloudHeader.meta`` of a LAS source: its header fields, records and ``pcstream_las``."""
    head_size, _, vlr_count = struct.unpack_from("<HII", template.head, 94)
    vlrs = parse_records(template.head[head_size:], vlr_count, extended=False)
    evlrs = parse_records(template.evlrs, _count_records(template.evlrs), extended=True)
    return {
        "pcstream_las": encode_las_meta(template),
        "version": str(header.version),
        "point_format": header.point_format.id,
        "point_record_length": header.point_format.size,
        "compressed": header.are_points_compressed,
        "copc": any((v.user_id, v.record_id) == ("copc", 1) for v in vlrs),
        "extra_dims": list(header.point_format.extra_dimension_names),
        "vlrs": [_record_info(v) for v in vlrs],
        "evlrs": [_record_info(v) for v in evlrs],
        "system_identifier": header.system_identifier,
        "generating_software": header.generating_software,
        "creation_date": header.creation_date.isoformat() if header.creation_date else None,
        "global_encoding": header.global_encoding.value,
        "file_source_id": header.file_source_id,
        "guid": str(header.uuid),
        "points_by_return": [int(c) for c in header.number_of_points_by_return],
    }


@functools.lru_cache(maxsize=32)
def crs_summary(wkt: str) -> tuple[str, int | None, bool]:
    """Name, EPSG code (identified when the WKT declares none: slow, hence the cache), geographic."""
    import pyproj

    crs = pyproj.CRS.from_wkt(wkt)
    return crs.name, crs.to_epsg(), crs.is_geographic


def _record_info(vlr: laspy.VLR) -> dict[str, object]:
    return {"user_id": vlr.user_id, "record_id": vlr.record_id, "description": vlr.description,
            "length": len(vlr.record_data)}


def typed_records(records: list[laspy.VLR]) -> VLRList:
    """Verbatim records parsed into laspy's known VLR classes (to read a CRS from them)."""
    return VLRList(vlr_factory(v) for v in records)


def merge_extra_bytes_vlrs(header: laspy.LasHeader) -> None:
    """Name the bytes a second Extra Bytes VLR describes (laspy reads only the first and calls
    the rest ``ExtraBytes``), when all of them together match the point record length."""
    blocks = header.vlrs.get("ExtraBytesVlr")
    if len(blocks) < 2:
        return
    merged = laspy.PointFormat(header.point_format.id)
    try:
        for block in blocks:
            for params in block.type_of_extra_dims():
                merged.add_extra_dimension(params)
    except (laspy.errors.LaspyException, ValueError, TypeError):
        return
    if merged.size == header.point_format.size:
        header.point_format = merged


def _c_string(raw: bytes) -> str | bytes:
    text = raw.split(b"\0", 1)[0]
    try:
        return text.decode("ascii")
    except UnicodeDecodeError:
        return text


def _count_records(buf: bytes) -> int:
    count, pos = 0, 0
    while pos + _EVLR_HEAD.size <= len(buf):
        pos += _EVLR_HEAD.size + _EVLR_HEAD.unpack_from(buf, pos)[3]
        count += 1
    return count


def parse_records(buf: bytes, count: int, *, extended: bool) -> list[laspy.VLR]:
    """``count`` (E)VLRs from ``buf`` as generic laspy VLRs holding their payload verbatim;
    ``ValueError`` when one runs past the end of ``buf``."""
    head = _EVLR_HEAD if extended else _VLR_HEAD
    kind = "EVLR" if extended else "VLR"
    out, pos = [], 0
    for index in range(count):
        if pos + head.size > len(buf):
            raise ValueError(f"{kind} {index} of {count} starts past the bytes left for them")
        _, user, record_id, length, description = head.unpack_from(buf, pos)
        end = pos + head.size + length
        if end > len(buf):
            raise ValueError(f"{kind} {index} ({_c_string(user)!r}, {record_id}) is longer than the bytes left for it")
        out.append(laspy.VLR(_c_string(user), record_id, _c_string(description), buf[pos + head.size:end]))
        pos = end
    return out


class Quantisation(NamedTuple):
    """``scale``, ``offset``: ``(3,) float64``; stored integer = round((x - offset) / scale)."""

    scale: FloatArray
    offset: FloatArray


def choose_quantisation(lo: FloatArray, hi: FloatArray, *, xyz_dtype: np.dtype,
                        origin: FloatArray | None = None, round_offset: bool = False) -> Quantisation:
    """The LAS scale and offset for coordinates in ``[lo, hi]`` (``(3,) float64`` each).

    The scale is the largest power of ten no coarser than the source precision: the spacing
    of ``xyz_dtype`` at the stored magnitude (relative to ``origin`` when the source stored
    coordinates shifted) for floats narrower than float64, 1e-4 units for float64, 1 for
    integers; coarser only where the extent would overflow the int32 range. The offset is
    ``lo``, rounded down to the scale when ``round_offset``.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    dtype = np.dtype(xyz_dtype)
    if dtype.kind == "f" and dtype.itemsize < 8:
        shift = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        magnitude = np.maximum(np.abs(lo - shift), np.abs(hi - shift))
        needed = np.spacing(magnitude.astype(dtype)).astype(np.float64)
    else:
        needed = np.full(3, 1e-4 if dtype.kind == "f" else 1.0)
    exponent = np.maximum(np.floor(np.log10(needed) + 1e-9), np.log10(_FINEST_SCALE))
    limit = (hi - lo) / _INT32_MAX
    coarse = 10.0 ** exponent < limit
    exponent[coarse] = np.ceil(np.log10(limit[coarse]) - 1e-9)
    scale = np.array([float(f"1e{int(e)}") for e in exponent])  # the double nearest to 10**e, like 0.01
    if coarse.any():
        log.warning("LAS scale coarsened to %s: the extent %s does not fit int32 at the source precision",
                    scale, hi - lo)
    offset = np.floor(lo / scale) * scale if round_offset else lo.copy()
    return Quantisation(scale, offset)


def new_layout(dims: Mapping[str, np.dtype], quantisation: Quantisation, *, version: str = "1.4",
               crs_wkt: str | None = None) -> LasLayout:
    """A header for a source with no LAS header, holding attributes ``dims`` (name → dtype);
    ``ValueError`` naming an attribute LAS extra bytes cannot hold."""
    colour = {"red", "green", "blue"} <= set(dims)
    if version == "1.4":
        point_format = 8 if colour and "nir" in dims else 7 if colour else 6
    else:
        point_format = 3 if colour and version >= "1.2" else 1
    header = laspy.LasHeader(version=laspy.header.Version.from_str(max(version, "1.1")), point_format=point_format)
    header.scales, header.offsets = quantisation.scale.copy(), quantisation.offset.copy()
    header.generating_software = f"pcstream {_package_version()}"
    header.global_encoding.wkt = point_format >= 6
    add_extra_dims(header, dims)
    if crs_wkt:
        _add_crs(header, crs_wkt)
    return LasLayout(header, [], HeaderFixes(minor_version=0 if version == "1.0" else None))


def add_extra_dims(header: laspy.LasHeader, dims: Mapping[str, np.dtype]) -> None:
    """Add to ``header``'s point format an extra-bytes dimension for every name in ``dims``
    it lacks; the Extra Bytes VLR is then laspy's (describing every extra dimension)."""
    present = set(header.point_format.dimension_names)
    params = [_extra_bytes_params(name, dt) for name, dt in dims.items() if name not in present]
    if not params:
        return
    header.vlrs = [v for v in header.vlrs if (v.user_id, v.record_id) != _EXTRA_BYTES]
    header.add_extra_dims(params)


def _extra_bytes_params(name: str, dtype: np.dtype) -> laspy.ExtraBytesParams:
    dt = np.dtype(dtype)
    base = {"b": np.dtype(np.uint8)}.get(dt.base.kind, dt.base)
    if base == np.float16:
        base = np.dtype(np.float32)
    count = dt.shape[0] if dt.ndim == 1 else 1
    if base.kind not in "uif" or dt.ndim > 1:
        raise ValueError(f"attribute {name!r}: LAS extra bytes cannot hold {dt}")
    if count > 3 and base != np.uint8:
        raise ValueError(f"attribute {name!r}: LAS extra bytes hold at most 3 {base} values per point, got {count}")
    if len(name.encode()) > 32:
        raise ValueError(f"attribute {name!r}: LAS extra-bytes names have at most 32 bytes")
    return laspy.ExtraBytesParams(name, base if count == 1 else np.dtype((base, (count,))))


def _add_crs(header: laspy.LasHeader, wkt: str) -> None:
    import pyproj

    try:
        header.add_crs(pyproj.CRS.from_wkt(wkt))
    except (pyproj.exceptions.CRSError, laspy.errors.LaspyException, ValueError, KeyError) as exc:
        log.warning("the CRS cannot be stored in this LAS header, written without one: %s", exc)


def _package_version() -> str:
    from pcstream import __version__

    return __version__
