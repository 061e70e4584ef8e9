"""The command lines make OpenMP's idle threads sleep instead of spin
(OMP_WAIT_POLICY=PASSIVE) unless the user chose a policy: on a busy machine
a spinning thread holds the core its descheduled partner needs
(benchmarks/busy_machine.py). Importing the library changes nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Runs a command line's module as `python -m` does, with --help (which exits
# before any work), and prints the policy its process ends with.
PROBE = """
import os, runpy, sys
sys.argv = ["prog", "--help"]
try:
    runpy.run_module(sys.argv_module, run_name="__main__", alter_sys=True)
except SystemExit:
    pass
print(os.environ.get("OMP_WAIT_POLICY"), "torch" in sys.modules)
"""


def probe(module: str, **env) -> list[str]:
    environment = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    environment.update(env)
    code = PROBE.replace("sys.argv_module", repr(module))
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=environment, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.split()[-2:]


@pytest.mark.parametrize(
    "module",
    [
        "mfdgeo.cli.train",
        "mfdgeo.cli.evaluate",
        "mfdgeo.cli.predict",
        "mfdgeo.cli.pipeline",
        "mfdgeo.cli.make_masks",
    ],
)
def test_the_command_lines_default_to_passive_waiting(module):
    assert probe(module)[0] == "PASSIVE"
    assert probe(module, OMP_WAIT_POLICY="ACTIVE")[0] == "ACTIVE"  # the user's choice stays


def test_importing_the_library_leaves_the_policy_alone():
    code = "import os, mfdgeo.engine, mfdgeo.ops; print(os.environ.get('OMP_WAIT_POLICY'))"
    environment = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=environment, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["None"]


def test_too_late_once_torch_runs():
    code = (
        "import os, torch\n"
        "from mfdgeo.cli.openmp import passive_waiting_by_default\n"
        "print(passive_waiting_by_default(), os.environ.get('OMP_WAIT_POLICY'))"
    )
    environment = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=environment, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["None", "None"]
