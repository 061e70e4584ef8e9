"""Datasets, training, evaluation and the command-line entry points
(`python -m mfdgeo.train.<name>`, or the `mfdgeo-<name>` console scripts)."""
