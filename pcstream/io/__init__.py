"""Chunked, lossless readers and writers, one module per format."""
from pcstream.io.base import Reader, WriteOptions, Writer
from pcstream.io.formats import FORMATS, format_of, open_reader, open_writer, read, read_coordinates, write
from pcstream.io.points import DEFAULT_CHUNK_POINTS, CloudHeader, PointChunk

__all__ = ["Reader", "Writer", "WriteOptions", "FORMATS", "format_of", "open_reader", "open_writer",
           "read", "read_coordinates", "write", "CloudHeader", "PointChunk", "DEFAULT_CHUNK_POINTS"]
