"""LAS / LAZ (1.0–1.4, point formats 0–10, COPC read as LAZ), chunked, lossless.

The reader yields ``xyz = X * scale + offset`` (float64) and every dimension of the point
format under laspy's name and dtype (bit fields as ``uint8`` sub-fields; a scaled extra-bytes
dimension as its scaled float64 value), those as deferred columns decoded on first access
(:mod:`pcstream.io.las_points`; :mod:`pcstream.io.points` says what a chunk keeps). Its header carries the source's LAS header as the
opaque ``meta["pcstream_las"]`` string (see :mod:`pcstream.io.las_meta`).

The writer reproduces that header when ``like.meta`` has it (same version, point format,
scale, offset, header fields, VLRs, EVLRs), so raw X/Y/Z and every dimension survive
LAS → anything → LAS unchanged; otherwise it builds a LAS 1.4 header that keeps the source's
precision. LAZ is written when the target's extension is ``.laz``.
"""
from __future__ import annotations

import logging
import math
import os
import shutil
import struct
from collections.abc import Iterator
from typing import BinaryIO, NoReturn

import laspy
import lazrs
import numpy as np
from laspy.vlrs.vlrlist import VLRList

from pcstream._typing import FloatArray
from pcstream.files import replacing
from pcstream.errors import FormatError, InputError
from pcstream.io import base
from pcstream.io.las_meta import (LAS_VERSIONS, LasLayout, Quantisation, add_extra_dims, choose_quantisation,
                                  crs_summary, decode_las_meta, describe, encode_las_meta, fix_header,
                                  merge_extra_bytes_vlrs, new_layout, parse_records, read_template,
                                  template_layout, typed_records)
from pcstream.io.las_points import RecordDecoder, raw_xyz, sub_fields
from pcstream.io.points import DECODE_BLOCK, CloudHeader, PointChunk

__all__ = ["Reader", "Writer", "encode_las_meta", "decode_las_meta", "record_decoder", "template_decoder"]

log = logging.getLogger("pcstream")

_XYZ = ("X", "Y", "Z")
_COLOURS = ("red", "green", "blue", "nir")
_WAVEFORM_FORMATS = (4, 5, 9, 10)
_LAS_ERRORS = (laspy.errors.LaspyException, lazrs.LazrsError, struct.error, ValueError, IndexError, EOFError)
_INT32 = np.iinfo(np.int32)
_LAS_HEADER_MIN = 227
LAZ_CHUNK_BYTES = 2**31  # at most this many bytes of points in one LAZ chunk (lazrs allocates a chunk at once)
LAZ_COUNT_PROBE = 128  # points decoded past a LAZ's count to find a short count (see Reader._check_compressed_count)


_CRS_WKT: dict[tuple[object, ...], str | None] = {}  # CRS records → WKT (see Reader._crs_wkt)


class Reader(base.Reader):
    """Chunked LAS/LAZ reader.

    ``check_bounds`` (default on): refuse a LAZ whose decoded points fall outside the header
    bounds (corrupt compressed data decodes silently to such points); for uncompressed LAS,
    where that can only mean stale header bounds, log a warning instead.
    """

    def __init__(self, path: str | os.PathLike[str], *, check_bounds: bool = True) -> None:
        super().__init__(path)
        self.check_bounds = check_bounds
        self._file = open(self.path, "rb")
        try:
            self._las = self._open()
            h = self._las.header
            self._decoder = RecordDecoder(h.point_format, np.array(h.scales, np.float64), np.array(h.offsets, np.float64))
            self.header = self._describe()
            self._raw_bounds = self._header_raw_bounds() if check_bounds else None
        except BaseException:
            self._file.close()
            raise
        self._warned_bounds = False

    def _open(self) -> laspy.LasReader:
        self._check_layout()
        try:
            las = laspy.LasReader(self._file, closefd=False, laz_backend=laspy.LazBackend.LazrsParallel,
                                  read_evlrs=False)
        except _LAS_ERRORS as exc:
            raise self.fail(f"bad LAS header: {exc}") from None
        header = las.header
        record = header.point_format.size
        if header.are_points_compressed and not header.vlrs.get("LasZipVlr"):
            raise self.fail("compressed point format but no LASzip VLR")
        laszip = header.vlrs.get("LasZipVlr")[0].record_data_bytes() if header.are_points_compressed else b""
        if not header.are_points_compressed and header.offset_to_point_data + header.point_count * record > self._size:
            whole = (self._size - header.offset_to_point_data) // record
            raise self.fail(f"truncated: the header says {header.point_count} points of {record} bytes, "
                            f"the file holds {whole}")
        try:
            self._template = read_template(self._file, header)
            self._layout = template_layout(self._template)
        except ValueError as exc:
            raise self.fail(str(exc)) from None
        header.evlrs = typed_records(self._layout.evlrs)
        merge_extra_bytes_vlrs(header)
        self._file.seek(header.offset_to_point_data)
        try:  # opens the decompressor now, so that a bad chunk table fails here
            las.point_source
        except _LAS_ERRORS as exc:
            raise self.fail(f"bad compressed data: {exc}") from None
        if header.are_points_compressed:
            self._check_compressed_count(header, laszip)
        else:
            self._check_record_count(header)
        return las

    def _short_count(self, count: int, more: str) -> FormatError:
        return self.fail(f"the header says {count:,} points, but {more}: its point count is wrong "
                         "(the file was edited or cut); refusing to read only part of it")

    def _check_record_count(self, header: laspy.LasHeader) -> None:
        """An uncompressed file's point data must end where the header's count says: whole
        records beyond it, before the EVLRs or waveform packets (or the end), mean a short count."""
        record = header.point_format.size
        ends = [self._size]
        if header.version.minor >= 4 and header.number_of_evlrs and header.start_of_first_evlr:
            ends.append(header.start_of_first_evlr)
        if header.version.minor >= 3 and header.global_encoding.waveform_data_packets_internal \
                and header.start_of_waveform_data_packet_record:
            ends.append(header.start_of_waveform_data_packet_record)
        end = min(e for e in ends if e >= header.offset_to_point_data)
        beyond = (end - header.offset_to_point_data) // record - header.point_count
        if beyond > 0:
            raise self._short_count(header.point_count,
                                    f"{header.point_count + beyond:,} whole point records lie in its point data")

    def _check_compressed_count(self, header: laspy.LasHeader, laszip: bytes) -> None:
        """A LAZ whose chunks hold more points than the header's count: variable-size chunks
        record their counts (compared exactly); with fixed-size chunks the last chunk is decoded
        :data:`LAZ_COUNT_PROBE` points past the count, which fails on a true count (the
        arithmetic decoder runs out of bytes: at most 8 extra points decode from what is left
        in the shared files) and succeeds on a count short by at least that many."""
        count = header.point_count
        try:
            vlr = lazrs.LazVlr(laszip)
        except _LAS_ERRORS as exc:
            raise self.fail(f"bad LASzip VLR: {exc}") from None
        with open(self.path, "rb") as fh:
            try:
                fh.seek(header.offset_to_point_data)
                table = lazrs.read_chunk_table(fh, vlr) if vlr.uses_variable_size_chunks() else None
            except _LAS_ERRORS as exc:
                raise self.fail(f"bad chunk table: {exc}") from None
            if table is not None:
                recorded = sum(int(points) for points, _ in table)
                if recorded > count:
                    raise self._short_count(count, f"its chunk table records {recorded:,}")
            elif count:
                fh.seek(0)
                las = laspy.LasReader(fh, closefd=False, laz_backend=laspy.LazBackend.Lazrs, read_evlrs=False)
                last = (count - 1) // vlr.chunk_size() * vlr.chunk_size()
                las.header.point_count = count + LAZ_COUNT_PROBE
                try:
                    las.seek(last)
                    las.read_points(count - last + LAZ_COUNT_PROBE)
                except _LAS_ERRORS:
                    pass  # the data ends where the count says (or is corrupt: reading it will say so)
                else:
                    raise self._short_count(count, f"its last chunk decodes at least {LAZ_COUNT_PROBE} points more")

    def _check_layout(self) -> None:
        """Magic bytes, version, and where the VLRs and the points lie, before laspy reads on."""
        self._size = self.path.stat().st_size
        head = self._file.read(_LAS_HEADER_MIN)
        if head[:4] != b"LASF":
            raise self.fail(f"not a LAS/LAZ file: it starts with {head[:4]!r}, not b'LASF'")
        if len(head) < _LAS_HEADER_MIN:
            raise self.fail(f"only {len(head)} bytes, too short for a LAS header")
        if head[24] != 1 or head[25] > 4:
            raise self.fail(f"unsupported LAS version {head[24]}.{head[25]}")
        if head[104] & 0x3F > 10:  # bits 6-7 flag compression
            raise self.fail(f"unsupported point format {head[104] & 0x3F}")
        scale, offset = struct.unpack_from("<3d", head, 131), struct.unpack_from("<3d", head, 155)
        if not all(math.isfinite(s) and s != 0 for s in scale) or not all(map(math.isfinite, offset)):
            raise self.fail(f"bad LAS header: scale {scale} and offset {offset} must be finite, the scale non-zero")
        header_size, start, vlr_count = struct.unpack_from("<HII", head, 94)
        if not _LAS_HEADER_MIN <= header_size <= start <= self._size:
            raise self.fail(f"bad LAS header: header size {header_size} and point data start {start} do not fit "
                            f"a file of {self._size} bytes")
        self._file.seek(0)
        try:
            records = parse_records(self._file.read(start)[header_size:], vlr_count, extended=False)
        except ValueError as exc:
            raise self.fail(f"bad VLRs: {exc}") from None
        laszip = next((r.record_data for r in records if r.user_id == "laszip encoded" and r.record_id == 22204), None)
        if head[104] & 0x80 and laszip is not None:
            self._check_chunk_table_size(head, header_size, start, laszip)
        self._file.seek(0)

    def _check_chunk_table_size(self, head: bytes, header_size: int, start: int, laszip: bytes) -> None:
        """The LAZ chunk table's offset and chunk count must fit the file and the point count:
        lazrs allocates what the table's header says before reading it, and a corrupt count
        aborts the process (out of memory) instead of raising."""
        if len(laszip) < 34 or len(laszip) != 34 + 6 * struct.unpack_from("<H", laszip, 32)[0]:
            raise self.fail(f"bad LASzip VLR: {len(laszip)} bytes do not hold the items it declares")
        items = [struct.unpack_from("<HHH", laszip, 34 + 6 * i) for i in range((len(laszip) - 34) // 6)]
        record = struct.unpack_from("<H", head, 105)[0]
        if not items or sum(size for _, size, _ in items) != record:
            raise self.fail(f"bad LASzip VLR: its items ({len(items)}) describe {sum(s for _, s, _ in items)} bytes "
                            f"a point, the header {record}")
        chunk_size = struct.unpack_from("<I", laszip, 12)[0]
        if chunk_size == 0 or (chunk_size != 0xFFFFFFFF and chunk_size * record > LAZ_CHUNK_BYTES):
            raise self.fail(f"bad LASzip VLR: chunks of {chunk_size:,} points (decoding one would take "
                            f"{chunk_size * record / 2**30:,.1f} GiB)")
        count = struct.unpack_from("<I", head, 107)[0]
        if head[25] >= 4 and header_size >= 255:
            self._file.seek(247)
            count = max(count, struct.unpack("<Q", self._file.read(8))[0])
        self._file.seek(start)
        offset = struct.unpack("<q", self._file.read(8).ljust(8, b"\0"))[0]
        if offset == -1:  # written last: the file's final 8 bytes hold the offset
            self._file.seek(max(self._size - 8, 0))
            offset = struct.unpack("<q", self._file.read(8).ljust(8, b"\0"))[0]
        if offset <= 0:
            return  # no chunk table (lazrs reads the chunks in order)
        if not start + 8 <= offset <= self._size - 8:
            raise self.fail(f"bad chunk table: its offset {offset} lies outside the compressed points "
                            f"({start + 8}..{self._size - 8})")
        self._file.seek(offset)
        _, chunks = struct.unpack("<II", self._file.read(8))
        most = count if chunk_size == 0xFFFFFFFF else -(-count // max(chunk_size, 1))
        if chunks > most + 1:
            raise self.fail(f"bad chunk table: {chunks:,} chunks for {count:,} points in chunks of {chunk_size:,}")

    def _describe(self) -> CloudHeader:
        h = self._las.header
        lo, hi = np.array(h.mins, dtype=np.float64), np.array(h.maxs, dtype=np.float64)
        crs_wkt = self._crs_wkt(h)
        meta = describe(h, self._template)
        if crs_wkt is not None:
            name, epsg, geographic = crs_summary(crs_wkt)
            meta.update(crs_name=name, epsg=epsg)
            if geographic and h.point_count and (np.abs(lo[:2]) > (180, 90)).any() | (np.abs(hi[:2]) > (180, 90)).any():
                log.warning("%s: the CRS %s is geographic but the x/y bounds are not degrees", self.path, name)
        return CloudHeader(
            format="laz" if h.are_points_compressed else "las", count=int(h.point_count), dims=dict(self._decoder.dims),
            bounds=(lo, hi), scale=np.array(h.scales, dtype=np.float64), offset=np.array(h.offsets, dtype=np.float64),
            crs_wkt=crs_wkt, xyz_dtype=np.dtype(np.int32), source=self.path, meta=meta,
        )

    def _header_raw_bounds(self) -> tuple[FloatArray, FloatArray] | None:
        """The header bounds in raw integer units, widened by one unit; None when the header has none."""
        h = self._las.header
        if not (np.any(h.mins) or np.any(h.maxs)):
            return None
        with np.errstate(all="ignore"):  # a scale so small that the bounds overflow: no bounds to check against
            lo, hi = (np.asarray(h.mins) - h.offsets) / h.scales - 1, (np.asarray(h.maxs) - h.offsets) / h.scales + 1
        return (lo, hi) if np.isfinite(lo).all() and np.isfinite(hi).all() else None

    def _crs_wkt(self, h: laspy.LasHeader) -> str | None:
        # pyproj takes ~50 ms per parse, and a survey of many tiles opens each file three times
        # (survey, counting pass, tiling) with the same few CRS records: parse each set once
        key = (bool(h.global_encoding.wkt),
               tuple((v.user_id, v.record_id, v.record_data_bytes()) for v in h.vlrs if v.user_id == "LASF_Projection"))
        if key in _CRS_WKT:
            return _CRS_WKT[key]
        try:  # a CRS record that does not parse must not stop the points from being read
            crs = h.parse_crs()
            wkt = None if crs is None else str(crs.to_wkt())
        except Exception as exc:  # noqa: BLE001 - pyproj and laspy's GeoTIFF parser raise many kinds
            log.warning("%s: the CRS records do not parse, reading without a CRS: %s", self.path, exc)
            return None
        if len(_CRS_WKT) < 256:
            _CRS_WKT[key] = wkt
        return wkt

    def _chunks(self, n: int, packed: bool = False) -> Iterator[PointChunk]:
        done = 0
        for records in self._records(n):
            decoded = self._decoder.decode(records)
            self._check_bounds(decoded.raw_lo, decoded.raw_hi, records, done)
            if packed:
                decoded.chunk.packed = np.asarray(records)  # a plain view: np.memmap's subclass stays inside
            yield decoded.chunk
            done += len(records)

    def _packed_chunks(self, n: int) -> Iterator[PointChunk]:
        return self._chunks(n, packed=True)

    def _coordinates(self, n: int) -> Iterator[FloatArray]:
        done = 0
        for records in self._records(n, coordinates_only=True):
            xyz, raw_lo, raw_hi = self._decoder.coordinates(records)
            self._check_bounds(raw_lo, raw_hi, records, done)
            yield xyz
            done += len(records)

    def _records(self, n: int, coordinates_only: bool = False) -> Iterator[np.ndarray]:
        """Raw record arrays of at most ``n`` points: memory-mapped one chunk at a time from an
        uncompressed file (no copy; each map covers one chunk's records and lives as long as
        that chunk's undecoded columns), decompressed by lazrs from a LAZ. With
        ``coordinates_only`` only X, Y, Z of a LAZ's records are defined: in point formats
        6–10 lazrs skips every other layer (returns and channel excepted), leaving those
        fields' bytes undefined."""
        h = self._las.header
        if h.point_count == 0:
            return
        if not h.are_points_compressed:
            dtype = h.point_format.dtype()
            for start in range(0, h.point_count, n):
                offset = h.offset_to_point_data + start * dtype.itemsize
                try:
                    records = np.memmap(self._file, dtype=dtype, mode="r", offset=offset,
                                        shape=(min(n, h.point_count - start),))
                except ValueError as exc:  # the file shrank since it was opened
                    raise self.fail(f"truncated point data after point {start} of {h.point_count}: {exc}") from None
                yield records
            return
        if coordinates_only:
            yield from self._coordinate_records(n)
            return
        yield from self._decompressed(self._las, n)

    def _coordinate_records(self, n: int) -> Iterator[np.ndarray]:
        """A LAZ's records with only the X, Y, Z layers decompressed, read through a reader of its
        own (its own file handle, so that it cannot move :attr:`_las`'s position)."""
        selection = laspy.DecompressionSelection.xy_returns_channel() | laspy.DecompressionSelection.Z
        with open(self.path, "rb") as fh:
            try:
                las = laspy.LasReader(fh, closefd=False, laz_backend=laspy.LazBackend.LazrsParallel,
                                      read_evlrs=False, decompression_selection=selection)
            except _LAS_ERRORS as exc:
                raise self.fail(f"bad LAS header: {exc}") from None
            yield from self._decompressed(las, n)

    def _decompressed(self, las: laspy.LasReader, n: int) -> Iterator[np.ndarray]:
        count = las.header.point_count
        records = las.chunk_iterator(n)
        done = 0
        while True:
            try:
                if done == 0:
                    las.seek(0)
                record = next(records, None)
            except _LAS_ERRORS as exc:
                raise self.fail(f"corrupt or truncated point data after point {done} of {count}: {exc}") from None
            if record is None:
                return
            yield record.array
            done += len(record)

    def _check_bounds(self, raw_lo: np.ndarray, raw_hi: np.ndarray, records: np.ndarray, done: int) -> None:
        if self._raw_bounds is None:
            return
        lo, hi = self._raw_bounds
        if (raw_lo >= lo).all() and (raw_hi <= hi).all():
            return
        raw = raw_xyz(records)
        outside = int(((raw < lo) | (raw > hi)).any(axis=1).sum())
        if self._las.header.are_points_compressed:
            raise self.fail(f"{outside} points after point {done} decode outside the header bounds: corrupt "
                            "compressed data (open with check_bounds=False if the header bounds are just stale)")
        if not self._warned_bounds:
            log.warning("%s: points lie outside the header bounds (stale header)", self.path)
            self._warned_bounds = True

    def close(self) -> None:
        self._file.close()


def record_decoder(header: CloudHeader) -> RecordDecoder | None:
    """The decoder of the point records the reader of ``header``'s LAS source yields as
    :attr:`PointChunk.packed`, rebuilt from the header alone (its ``pcstream_las`` template,
    scale and offset), or None when ``header`` is not a LAS source's or the rebuilt decoder
    would not give exactly ``header.dims``."""
    text = header.meta.get("pcstream_las")
    if header.format not in ("las", "laz") or not isinstance(text, str) or header.scale is None or header.offset is None:
        return None
    decoder = template_decoder(text, header.scale, header.offset)
    same = list(decoder.dims.items()) == [(k, np.dtype(v)) for k, v in header.dims.items()]
    return decoder if same else None


def template_decoder(text: str, scale: FloatArray, offset: FloatArray) -> RecordDecoder:
    """The decoder of the point records of the LAS source whose ``pcstream_las`` template is
    ``text``, quantised by ``scale``, ``offset`` ((3,) float64); ValueError when malformed."""
    point_format = template_layout(decode_las_meta(text)).header.point_format
    return RecordDecoder(point_format, np.asarray(scale, np.float64), np.asarray(offset, np.float64))


class Writer(base.Writer):
    """Chunked LAS/LAZ writer. After writing, :attr:`chosen_scale` / :attr:`chosen_offset`
    hold the quantisation used and :attr:`dropped_invalid` the NaN/inf points dropped."""

    _io_errors = (OSError, lazrs.LazrsError)  # lazrs reports a failed write as its own error

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader,
                 options: base.WriteOptions = base.WriteOptions()) -> None:
        super().__init__(path, like, options)
        if options.las_version not in (None, *LAS_VERSIONS):
            raise InputError(f"{self.path}: las_version must be one of {', '.join(LAS_VERSIONS)}, "
                             f"got {options.las_version!r}")
        if set(like.dims) & {"x", "y", "z", *_XYZ}:
            raise InputError(f"{self.path}: attributes named x/y/z clash with the coordinates")
        self.compress = self.path.suffix.lower() == ".laz"
        self._clipped_intensity = 0
        self._file: BinaryIO | None = None
        self._las: laspy.LasWriter | None = None
        self._records = np.zeros(0, np.uint8)
        bounds = like.bounds if like.bounds is not None and np.isfinite(np.asarray(like.bounds, np.float64)).all() else None
        # without bounds (or a source scale) the quantisation waits for the first chunk
        self._pending = "pcstream_las" not in like.meta and like.scale is None and bounds is None
        if "pcstream_las" in like.meta:
            self._layout = self._template_layout()
        else:
            self._layout = self._new_layout(self._quantisation(*(bounds or (np.zeros(3), np.zeros(3))), round_offset=False))
        self._set_quantisation(Quantisation(self._layout.header.scales, self._layout.header.offsets))

    def _template_layout(self) -> LasLayout:
        try:
            layout = template_layout(decode_las_meta(self.like.meta["pcstream_las"]), version=self.options.las_version)
            add_extra_dims(layout.header, self.like.dims)
        except ValueError as exc:
            raise InputError(f"{self.path}: the LAS header carried from {self.like.source}: {exc}") from None
        if layout.header.global_encoding.waveform_data_packets_internal and layout.fixes.waveform_evlr is None:
            log.warning("%s: the source's internal waveform data packets are not copied", self.path)
        return layout

    def _new_layout(self, quantisation: Quantisation) -> LasLayout:
        try:
            return new_layout(self.like.dims, quantisation, version=self.options.las_version or "1.4",
                              crs_wkt=self.like.crs_wkt)
        except ValueError as exc:
            raise InputError(f"{self.path}: {exc}") from None

    def _quantisation(self, lo: FloatArray, hi: FloatArray, *, round_offset: bool) -> Quantisation:
        if self.like.scale is not None:
            offset = lo if self.like.offset is None else self.like.offset
            return Quantisation(np.asarray(self.like.scale, np.float64), np.asarray(offset, np.float64))
        return choose_quantisation(lo, hi, xyz_dtype=self.like.xyz_dtype, round_offset=round_offset,
                                   origin=self.like.meta.get("pcstream_origin"))

    def _set_quantisation(self, quantisation: Quantisation) -> None:
        header = self._layout.header
        header.scales, header.offsets = np.array(quantisation.scale, np.float64), np.array(quantisation.offset, np.float64)
        self.chosen_scale: FloatArray = header.scales.copy()
        self.chosen_offset: FloatArray = header.offsets.copy()
        if "pcstream_las" not in self.like.meta and not self._pending:
            log.info("%s: LAS %s point format %d, scale %s, offset %s", self.path, header.version,
                     header.point_format.id, self.chosen_scale, self.chosen_offset)

    def _write(self, chunk: PointChunk) -> None:
        finite = np.isfinite(chunk.xyz)
        if not finite.all():
            rows = np.asarray(finite.all(axis=1))
            invalid = len(chunk) - int(rows.sum())
            if not self.options.drop_invalid:
                raise InputError(f"{self.path}: {invalid} of {len(chunk)} points in this chunk have NaN or infinite "
                                 "coordinates, which LAS cannot store (convert --drop-invalid, or "
                                 "WriteOptions(drop_invalid=True), drops them)")
            self.dropped_invalid += invalid
            chunk = chunk.take(rows)
        if len(chunk) == 0:
            return
        if self._pending:
            self._pending = False
            self._set_quantisation(self._quantisation(chunk.xyz.min(axis=0), chunk.xyz.max(axis=0), round_offset=True))
        point_format = self._layout.header.point_format
        record = laspy.PackedPointRecord(self._record_buffer(len(chunk), point_format.dtype()), point_format)
        raw_lo, raw_hi = self._quantise_into(chunk.xyz, raw_xyz(record.array))
        packed: dict[str, np.ndarray] = {}  # bit sub-fields or-ed into their byte, stored once
        for name in self.like.dims:
            dim = point_format.dimension_by_name(name)
            values = self._encode(name, chunk.attrs[name], dim)
            if dim.kind == laspy.DimensionKind.BitField:
                composed, shift, _ = sub_fields(point_format.id)[name]
                packed[composed] = packed.get(composed, np.uint8(0)) | (values << shift)
            else:
                record.array[name] = values
        for composed, byte in packed.items():
            record.array[composed] = byte
        self._append(record.array, raw_lo, raw_hi)

    def takes_records(self, source: CloudHeader) -> bool:
        """True when ``source``'s LAS records have this file's record layout, scale and offset,
        so that written as they are they keep every raw X/Y/Z and dimension."""
        decoder = record_decoder(source)
        header = self._layout.header
        return (decoder is not None and not self._pending and decoder.point_format.dtype() == header.point_format.dtype()
                and np.array_equal(decoder.scale, header.scales) and np.array_equal(decoder.offset, header.offsets))

    def write_records(self, records: np.ndarray) -> None:
        with self._naming_failures():
            self._write_records(records)

    def _write_records(self, records: np.ndarray) -> None:
        point_format = self._layout.header.point_format
        if records.dtype != point_format.dtype():
            raise ValueError(f"{self.path}: records of another layout than point format {point_format.id}'s")
        if len(records):
            raw = raw_xyz(records)
            self._append(records, np.array([raw[:, a].min() for a in range(3)]), np.array([raw[:, a].max() for a in range(3)]))

    def _append(self, records: np.ndarray, raw_lo: np.ndarray, raw_hi: np.ndarray) -> None:
        """Hand ``records: (N,)`` (N ≥ 1) whose raw X/Y/Z span ``raw_lo..raw_hi`` ((3,)) to laspy's
        point writer, growing the header's count, bounds and points by return here: laspy's
        ``LasWriter.write_points`` does the same checks and sums but counts the returns with
        ``np.unique`` (a sort) and rescans X/Y/Z, ~65 ms per million points (writing uncompressed
        LAS to memory took 152–175 ms per million points with it, 126–137 without)."""
        las = self._writer()
        header = las.header
        if header.max_point_count() - header.point_count < len(records):
            raise InputError(f"{self.path}: {header.point_count + len(records)} points would exceed the "
                             f"{header.max_point_count()} a LAS {header.version} file can hold")
        # laspy's formula, raw * scale + offset, on the extremes: the same float64 bounds
        header.mins = np.minimum(header.mins, raw_lo * header.scales + header.offsets)
        header.maxs = np.maximum(header.maxs, raw_hi * header.scales + header.offsets)
        composed, shift, mask = sub_fields(header.point_format.id)["return_number"]
        returns = np.bincount((records[composed] >> shift) & mask, minlength=16)
        header.number_of_points_by_return[:15] += returns[1:16].astype(np.uint64)  # return number 0 counts nowhere
        header.point_count += len(records)
        record = laspy.PackedPointRecord(records, header.point_format)
        for extra_bytes in header.vlrs.get("ExtraBytesVlr")[:1]:  # its dimensions' min / max, as laspy keeps them
            extra_bytes.grow(record)
        las.point_writer.write_points(record)
        self.count += len(records)

    def _record_buffer(self, n: int, dtype: np.dtype) -> np.ndarray:
        """``(n,)`` zeroed records of ``dtype``, in one buffer reused from chunk to chunk: a fresh
        one costs a page fault per 4 KiB on first write (~15 % of a chunk's packing). Every
        chunk writes the same fields, so the others stay zero."""
        if len(self._records) < n or self._records.dtype != dtype:
            self._records = np.zeros(n, dtype)
        return self._records[:n]

    def _quantise_into(self, xyz: FloatArray, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``xyz: (N, 3) float64`` (N ≥ 1) → ``raw: (N, 3) int32`` LAS coordinates (a view into
        the records), one axis of :data:`DECODE_BLOCK` rows at a time: long inner loops over a
        cache-resident buffer (whole-array (N, 3) arithmetic is ~6× slower). Returns the raw
        range, ``(3,)`` lowest and highest; InputError on int32 overflow."""
        buffer = np.empty(min(len(xyz), DECODE_BLOCK))
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for start in range(0, len(xyz), DECODE_BLOCK):
            block = buffer[:min(DECODE_BLOCK, len(xyz) - start)]
            rows = slice(start, start + len(block))
            for axis in range(3):
                np.subtract(xyz[rows, axis], self.chosen_offset[axis], out=block)
                np.divide(block, self.chosen_scale[axis], out=block)
                np.rint(block, out=block)
                low, high = block.min(), block.max()
                if low < _INT32.min or high > _INT32.max:
                    self._overflow(xyz)
                lo[axis], hi[axis] = min(lo[axis], low), max(hi[axis], high)
                raw[rows, axis] = block
        return lo, hi

    def _overflow(self, xyz: FloatArray) -> NoReturn:
        raw = np.rint((xyz - self.chosen_offset) / self.chosen_scale)
        low, high = raw.min(axis=0), raw.max(axis=0)
        axis = np.flatnonzero((low < _INT32.min) | (high > _INT32.max))[0]
        raise InputError(f"{self.path}: {'xyz'[axis]} coordinates overflow the LAS int32 range at scale "
                         f"{self.chosen_scale[axis]:g} and offset {self.chosen_offset[axis]:.10g} "
                         f"(stored values {low[axis]:.0f}..{high[axis]:.0f})")

    def _encode(self, name: str, values: np.ndarray, dim: laspy.DimensionInfo) -> np.ndarray:
        """``values`` of attribute ``name`` as the raw values LAS dimension ``dim`` stores."""
        values = np.asarray(values)
        target = np.dtype(np.uint8) if dim.dtype is None else dim.dtype.base
        if not dim.is_standard and dim.is_scaled:
            values = (values - dim.offsets) / dim.scales
        elif name in _COLOURS and values.dtype == np.uint8 and target == np.uint16:
            return values.astype(np.uint16) * np.uint16(257)
        elif name == "intensity" and values.dtype != np.uint16:
            rounded = np.rint(np.nan_to_num(values.astype(np.float64)))
            clipped = np.clip(rounded, 0, 65535)
            self._clipped_intensity += int(np.count_nonzero(clipped != rounded))
            return clipped.astype(np.uint16)
        if values.dtype == target and dim.kind != laspy.DimensionKind.BitField:
            return values
        if target.kind in "ui" and len(values):
            if values.dtype.kind == "f":
                if not np.isfinite(values).all():
                    raise InputError(f"{self.path}: attribute {name!r} has NaN/inf values, LAS {target} cannot hold them")
                values = np.rint(values)
            low, high = values.min(), values.max()
            info = np.iinfo(target)
            lowest, highest = (0, 2**dim.num_bits - 1) if dim.kind == laspy.DimensionKind.BitField else (info.min, info.max)
            if low < lowest or high > highest:
                raise InputError(f"{self.path}: attribute {name!r} has values {low}..{high}, outside the "
                                 f"range {lowest}..{highest} of its LAS dimension")
        return values.astype(target)

    def _writer(self) -> laspy.LasWriter:
        if self._las is None:
            self._file = self._open_temporary("w+b")
            backend = laspy.LazBackend.LazrsParallel if self.compress else None
            self._las = laspy.LasWriter(self._file, self._layout.header, do_compress=self.compress,
                                        laz_backend=backend, closefd=False)
        return self._las

    def _finish(self) -> None:
        writer = self._writer()
        evlrs = VLRList(self._layout.evlrs)
        if evlrs:
            writer.write_evlrs(evlrs)
        writer.close()
        assert self._file is not None
        starts = np.cumsum([writer.header.start_of_first_evlr] + [60 + len(v.record_data) for v in evlrs])
        self._file.seek(0)
        block = self._file.read(235)
        self._file.seek(0)
        self._file.write(fix_header(block, self._layout.fixes, point_count=writer.header.point_count,
                                    by_return=[int(c) for c in writer.header.number_of_points_by_return],
                                    evlr_offsets=[int(s) for s in starts[:-1]]))
        self._file.close()
        self._copy_waveforms()
        self._announce_recounted_returns(writer.header)
        if self.dropped_invalid:
            log.warning("%s: dropped %d points with NaN/inf coordinates", self.path, self.dropped_invalid)
        if self._clipped_intensity:
            log.warning("%s: %d intensity values clipped into 0..65535", self.path, self._clipped_intensity)

    def _announce_recounted_returns(self, written: laspy.LasHeader) -> None:
        """Warn when every point of a LAS source was written but the output's counts by return
        (recounted from the records) differ from the source header's: a header that misstated them."""
        if "pcstream_las" not in self.like.meta or written.point_count != self.like.count:
            return
        stated = [int(c) for c in self._layout.header.number_of_points_by_return]
        counted = [int(c) for c in written.number_of_points_by_return]
        if stated != counted:
            trim = max((i for i, pair in enumerate(zip(stated, counted)) if any(pair)), default=0) + 1
            log.warning("%s: the source header's point counts by return %s differ from its records' %s; the "
                        "output states the records' counts", self.path, stated[:trim], counted[:trim])

    def _copy_waveforms(self) -> None:
        """Waveform point formats point into a ``.wdp`` file beside the LAS: copy the source's."""
        header = self._layout.header
        if header.point_format.id not in _WAVEFORM_FORMATS or header.global_encoding.waveform_data_packets_internal:
            return
        source = self.like.source
        sibling = next((p for p in (source.with_suffix(".wdp"), source.with_suffix(".WDP")) if p.is_file()),
                       None) if source is not None else None
        target = self.path.with_suffix(".wdp")
        if sibling is None:
            log.warning("%s: waveform point format %d but no .wdp file beside the source %s: the wavepacket "
                        "offsets point into a file that is not there", self.path, header.point_format.id, source)
        elif sibling.resolve() != target.resolve():
            with replacing(target) as out, open(sibling, "rb") as packets:
                shutil.copyfileobj(packets, out)

    def _discard(self) -> None:
        if self._file is not None:
            self._file.close()
