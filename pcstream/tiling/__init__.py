"""Tiling: the tile grid and adaptive tile boxes (half-open ownership, halos) and the Zarr tile store."""
from pcstream.tiling.boxes import BoxTiling, Tiling, tiling_from_dict
from pcstream.tiling.grid import HaloCopies, TileGrid, coarse_counts, grid_for, tile_counts
from pcstream.tiling.store import TileData, TileStore, create_store, read_marker, read_result, write_points, write_result

__all__ = ["TileGrid", "BoxTiling", "Tiling", "tiling_from_dict", "HaloCopies", "grid_for", "tile_counts", "coarse_counts", "TileData", "TileStore",
           "create_store", "write_points", "write_result", "read_result", "read_marker"]
