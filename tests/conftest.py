import inspect
import os
import shutil
import warnings
from pathlib import Path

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


# The tests marked ``slow`` here (pyproject.toml registers the marker; `make test-fast`
# deselects them): a file name marks its every test, "file::test" one test with all its
# parameters. Chosen from --durations=0 on the shared 2-core machine (seconds: setup,
# call and teardown, all parameters): 5 s or more, and whole files where module
# fixtures that train or render make up most of the time (marking only their first
# test would move the fixture's cost to the next one).
SLOW = (
    "test_benchmarks.py",  # 11 benchmark scripts in subprocesses, 310 s
    "test_trainer.py",  # 200 s
    "test_trainer_resume.py",  # SIGKILL, torchrun: 180 s
    "test_faults.py",  # fault injection into tiny runs: 100 s
    "test_bad_files.py::test_training_on_a_corrupt_calibration_file_stops_in_one_line",
    "test_bad_files.py::test_training_on_a_corrupt_velodyne_file_stops_in_one_line",
    "test_make_masks.py",  # 52 s
    "test_evaluate.py",  # 45 s
    "test_pipeline.py::test_report_holds_every_stage_and_table",  # the 4 stages: 37 s
    "test_pipeline.py::test_report_numbers_are_those_of_evaluate",
    "test_pipeline.py::test_one_figure_per_test_sequence",
    "test_pipeline.py::test_reruns_skip_redo_and_resume",  # 28 s
    "test_speed_options.py::test_channels_last_is_float_noise",  # 60 s
    "test_speed_options.py::test_bfloat16_is_within_the_noise_of_one_bfloat16_rounding_of_the_inputs",  # noqa: E501
    "test_speed_options.py::test_fused_and_foreach_adam_are_the_loop_up_to_rounding",  # 12 s
    "test_loader.py::test_source_checkout_without_build_compiles_csrc_just_in_time",  # 108 s
    "test_loader.py::test_first_call_inside_torch_compile_loads_the_kernels",  # 8 s
    "test_loader.py::test_importing_data_geometry_and_ops_loads_no_extension",  # 6 s
    "test_models.py::test_output_shapes",  # 35 s
    "test_models.py::test_fusion_learns_through_the_depth_path_without_cost_volume_gradients",
    "test_data.py::test_generator_writes_kitti_raw_and_is_deterministic",  # 16 s
    "test_manydepth_checkpoints.py::test_save_writes_manydepth_names_and_round_trips",  # 13 s
    "test_manydepth_checkpoints.py::test_depth_matches_manydepth",  # 8 s
    "test_manydepth_checkpoints.py::test_pose_and_teacher_match_manydepth",  # 5 s
    "test_op_contracts.py::test_gradcheck",  # 11 s
    "test_op_contracts.py::test_torch_compile_fullgraph",  # 5 s
    "test_predict.py::test_motorcycle_depth_files",  # 11 s
    "test_predict.py::test_command_line",  # 6 s
    # The three tests of the rendered traffic fixture (7 s) and its benchmark (6 s).
    "test_motion_truth.py::test_instance_masks_and_objects_agree_with_the_motion_mask",
    "test_motion_truth.py::test_motion_statistics_are_written_and_add_up",
    "test_motion_truth.py::test_mask_oracle_benchmark_reports_the_ceiling_by_kind",
    # The diagnosis scripts in subprocesses: 44 s.
    "test_diagnosis.py::test_matching_ceiling_benchmark_reports_every_row",
    "test_diagnosis.py::test_the_diagnosis_scripts_fail_in_one_line",
    "test_diagnosis.py::test_pose_accuracy_benchmark_reports_medians_and_the_ate",
    "test_diagnosis.py::test_matching_ceiling_with_a_truthful_pose_net",  # 7 s
    "test_diagnosis.py::test_matching_ceiling_without_weights_sweeps_the_image_at_any_size",
)


def pytest_collection_modifyitems(config, items):
    slow = pytest.mark.slow
    modules = {}
    for item in items:
        modules[item.path.name] = getattr(item, "module", None)
        for key in (item.path.name, f"{item.path.name}::{item.originalname}"):
            if key in SLOW:
                item.add_marker(slow)
    # A renamed test would silently join the fast selection: say so.
    for key in SLOW:
        file, _, name = key.partition("::")
        if name and file in modules and not hasattr(modules[file], name):
            warnings.warn(f"conftest.SLOW names {key!r}, which is not a test", stacklevel=1)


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
