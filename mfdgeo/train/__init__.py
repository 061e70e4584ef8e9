"""Datasets, training, evaluation and command-line entry points (`python -m mfdgeo.train.<name>`)."""
