import inspect
import os
import shutil
from pathlib import Path

# The Triton kernels run on CPU tensors in Triton's interpreter, which must be
# on before Triton is first imported (tests/test_triton_*.py), unless they are
# tested on a GPU (MFDGEO_TRITON_DEVICE=cuda: benchmarks/gpu_check.sh). The
# ahead-of-time compile runs in a subprocess without it (test_triton_aot.py).
if os.environ.get("MFDGEO_TRITON_DEVICE", "cpu") == "cpu":
    os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest
import torch
from hypothesis import HealthCheck, settings

settings.register_profile(
    "mfdgeo",
    max_examples=int(os.environ.get("MFDGEO_HYPOTHESIS_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("mfdgeo")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "requires_cpp: needs the C++ extension (skipped, with the reason, without it)"
    )


def pytest_runtest_setup(item):
    if item.get_closest_marker("requires_cpp") is None:
        return
    import mfdgeo.ops as ops

    info = ops.backend_info()
    if info.backend != "cpp":
        pytest.skip(f"C++ extension not available: {info.reason}")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def threads():
    """``threads(n)`` sets torch's intra-op thread count for the test and
    restores it afterwards."""
    previous = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def module_tmp(tmp_path_factory, request):
    """``module_tmp(name)``: a new folder for a module's shared fixtures,
    removed when the module's tests are done unless one of them failed.
    Trained runs take 0.1-1 GB each and CI's disk is shared, so they must not
    pile up until the session ends (passing tests' ``tmp_path`` folders go at
    once: ``tmp_path_retention_policy``)."""
    failed_before = request.session.testsfailed
    made = []

    def make(name: str):
        made.append(tmp_path_factory.mktemp(name))
        return made[-1]

    yield make
    if request.session.testsfailed == failed_before:
        for folder in made:
            shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory):
    """``synthetic_data(into=None, **kwargs)``: a dataset in the KITTI raw
    layout that ``mfdgeo.data.scene_writer.generate(root, **kwargs)`` writes,
    rendered once per session for each distinct set of arguments (defaults
    filled in; ``workers`` does not change the output and is not part of the
    key). Modules that ask for the same arguments share one folder, which
    nobody may write into (checked when the session ends); with ``into``, a
    copy of it in that folder is returned instead, to write into."""
    from mfdgeo.data.scene_writer import generate

    signature = inspect.signature(generate)
    made = {}

    def get(into=None, **kwargs):
        bound = signature.bind(None, **kwargs)
        bound.apply_defaults()
        arguments = {k: v for k, v in bound.arguments.items() if k not in ("out", "progress")}
        key = tuple(sorted((k, v) for k, v in arguments.items() if k != "workers"))
        if key not in made:
            root = tmp_path_factory.mktemp("synthetic")
            generate(str(root), **{**arguments, "progress": False})
            made[key] = root, _file_states(root)
        root = made[key][0]
        if into is None:
            return root
        shutil.copytree(root, into, dirs_exist_ok=True)
        return Path(into)

    yield get
    changed = [str(root) for root, states in made.values() if _file_states(root) != states]
    assert not changed, f"tests wrote into shared synthetic datasets: {changed} (use into=)"


def _file_states(root: Path) -> dict:
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
        if p.is_file()
    }
