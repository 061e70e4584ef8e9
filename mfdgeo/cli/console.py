"""The console scripts (``mfdgeo-train``, ``mfdgeo-evaluate``, ...): each runs
its module's ``main`` and exits 0. The modules' ``main`` returns a result
dict for callers in Python, which a console script must not pass to
``sys.exit``. Each module is imported only when its script runs, so that
``--help`` of one does not import the others."""

from __future__ import annotations

import importlib


def _entry(module: str):
    """The console script of ``mfdgeo.cli.<module>``."""

    def run() -> None:
        importlib.import_module(f"mfdgeo.cli.{module}").main()

    run.__name__ = module
    run.__doc__ = f"``mfdgeo-{module.replace('_', '-')}``: ``python -m mfdgeo.cli.{module}``."
    return run


train, evaluate, predict = _entry("train"), _entry("evaluate"), _entry("predict")
make_masks, pipeline = _entry("make_masks"), _entry("pipeline")
synthetic, export_gt, export = _entry("synthetic"), _entry("export_gt"), _entry("export")
