"""Whole-BTF jobs: the resumable job manifest and where slices are computed (this process, local
workers, Dask, a GPU)."""
