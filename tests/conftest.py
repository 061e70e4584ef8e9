import os
import shutil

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
