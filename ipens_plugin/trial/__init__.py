"""Whole trials: hundreds of plants run on Dask (local or through dask-jobqueue), resumable, one trait table."""
