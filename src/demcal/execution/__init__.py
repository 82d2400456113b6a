"""Executing runs: run folders, the driver of one run, backends (local, Slurm) and the batch runner."""
