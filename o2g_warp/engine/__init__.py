"""Tile engine: content-addressed tile tasks run on Dask distributed."""
