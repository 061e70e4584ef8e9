"""``--help`` and a bad option answer at once: the parsers import nothing
heavy (torch is imported only once the options are checked), so that the
command lines' help prints in well under a second."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*argv) -> tuple[subprocess.CompletedProcess, float]:
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    return done, time.perf_counter() - start


@pytest.mark.parametrize(
    "module",
    [
        "mfdgeo.engine.options",
        "mfdgeo.engine.config",
        "mfdgeo.cli.train",
        "mfdgeo.cli.evaluate",
        "mfdgeo.cli.synthetic",
        "mfdgeo.cli.predict",
        "mfdgeo.cli.export",
        "mfdgeo.cli.console",
    ],
)
def test_the_parsers_do_not_import_torch(module):
    done, _ = run("-c", f"import sys, {module}; print('torch' in sys.modules)")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


@pytest.mark.parametrize("module", ["train", "evaluate", "synthetic", "predict"])
def test_help_is_quick(module):
    # Well under 1 s on an idle machine (0.2 s measured); 5 s leaves room for a loaded one.
    done, seconds = run("-m", f"mfdgeo.cli.{module}", "--help")
    assert done.returncode == 0, done.stderr
    assert f"python -m mfdgeo.cli.{module}" in done.stdout
    assert seconds < 5, seconds


@pytest.mark.parametrize("module", ["train", "evaluate"])
def test_a_bad_option_is_refused_without_torch(module):
    code = (
        "import sys\n"
        f"from mfdgeo.cli import {module} as m\n"
        "try:\n"
        "    m.main(['--no_such_option'])\n"
        "except SystemExit as e:\n"
        "    print(e.code, 'torch' in sys.modules)\n"
    )
    done, _ = run("-c", code)
    assert done.stdout.split() == ["2", "False"], done.stderr
    assert "unrecognized arguments: --no_such_option" in done.stderr


def test_synthetic_layouts_are_the_scenes():
    from mfdgeo.cli import synthetic
    from mfdgeo.data import scenes

    assert synthetic.LAYOUTS == scenes.LAYOUTS
    assert synthetic.DEFAULT_MOVING == scenes.DEFAULT_MOVING


def test_the_eval_splits_are_the_librarys():
    from mfdgeo.cli import evaluate
    from mfdgeo.data import kinds
    from mfdgeo.tasks import evaluation

    assert evaluation.SPLITS == kinds.EVAL_SPLITS
    assert evaluate.build_parser()._option_string_actions["--eval_split"].choices == (
        kinds.EVAL_SPLITS
    )


def test_predicts_modes_are_the_libraries():
    from mfdgeo.cli import predict
    from mfdgeo.engine.networks import PREDICT_MODES

    assert predict.MODES == tuple(PREDICT_MODES)
