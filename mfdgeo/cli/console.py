"""The console scripts (``mfdgeo-train``, ``mfdgeo-evaluate``, ...): each runs
its module's ``main`` and exits 0. The modules' ``main`` returns a result
dict for callers in Python, which a console script must not pass to
``sys.exit``. Each module is imported only when its script runs, so that
``--help`` of one does not import the others."""

from __future__ import annotations

import importlib


def _run(module: str) -> None:
    importlib.import_module(f"mfdgeo.cli.{module}").main()


def train() -> None:
    _run("train")


def evaluate() -> None:
    _run("evaluate")


def predict() -> None:
    _run("predict")


def make_masks() -> None:
    _run("make_masks")


def pipeline() -> None:
    _run("pipeline")


def synthetic() -> None:
    _run("synthetic")


def export_gt() -> None:
    _run("export_gt")
