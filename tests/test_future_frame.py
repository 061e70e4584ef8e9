"""ManyDepth's --use_future_frame: the cost volume matches frame +1 besides
the earlier frames, with a pose composed frame to frame from the target."""

import json

import pytest
import torch
from helpers import random_pose

from benchmarks.step_inputs import synthetic_batch, trainer_options
from mfdgeo.engine import config as config_module
from mfdgeo.engine.networks import broken_chains, matching_chain, matching_poses
from mfdgeo.engine.recipes import matching_offsets
from mfdgeo.engine.trainer import Trainer
from mfdgeo.tasks.evaluation import describe, disparity_file_tag, matching_frames


class RecordingPose:
    """A pose net whose answer for (frame a, frame b, offset) is a fixed
    random rigid transform; the frames are told apart by their constant
    value. Records every call."""

    def __init__(self):
        self.table, self.calls = {}, []
        self.generator = torch.Generator().manual_seed(0)

    def __call__(self, a, b, offset):
        key = (int(a[0, 0, 0, 0]), int(b[0, 0, 0, 0]), offset)
        self.calls.append(key)
        if key not in self.table:
            self.table[key] = random_pose(self.generator, max_angle=0.5, max_translation=1.0)
        return self.table[key].expand(a.shape[0], 4, 4)


def frames_of(offsets):
    return {f: torch.full((2, 3, 4, 5), float(f)) for f in [0, *matching_chain(offsets)]}


def test_the_chain_holds_every_frame_between_the_target_and_each_offset():
    assert matching_chain([-1]) == [-1]
    assert matching_chain([1, -1]) == [-1, 1]
    assert matching_chain([1, -3]) == [-1, -2, -3, 1]
    assert matching_chain([2]) == [1, 2]
    assert matching_offsets([-1, -2], True) == [1, -1, -2]
    assert matching_offsets([-1], False) == [-1]


def test_poses_are_composed_towards_the_target_in_each_direction():
    pose = RecordingPose()
    offsets = [2, 1, -1, -2]
    T = matching_poses(pose, frames_of(offsets), offsets)
    M = pose.table
    # ManyDepth: fi > 0 from [fi - 1, fi] (not inverted), fi < 0 from [fi, fi + 1]
    # inverted (the pose net's offset sign), each times the pose before it.
    wanted = {
        1: M[(0, 1, 1)],
        2: M[(1, 2, 1)] @ M[(0, 1, 1)],
        -1: M[(0, -1, -1)],
        -2: M[(-1, -2, -1)] @ M[(0, -1, -1)],
    }
    for i, f in enumerate(offsets):
        torch.testing.assert_close(T[:, i], wanted[f].expand(2, 4, 4), rtol=0, atol=0)
    # One pose-net pass per step of each chain, none twice.
    assert sorted(pose.calls) == sorted(M)
    assert len(pose.calls) == 4
    # The composition is not commutative here: the order is what is tested.
    assert (M[(1, 2, 1)] @ M[(0, 1, 1)] - M[(0, 1, 1)] @ M[(1, 2, 1)]).abs().max() > 1e-3


def test_a_missing_frame_breaks_only_the_poses_composed_through_it():
    offsets = [2, 1, -1, -2]
    flags = {f: torch.tensor([False, False]) for f in matching_chain(offsets)}
    flags[1] = torch.tensor([True, False])
    flags[-2] = torch.tensor([False, True])
    broken = broken_chains(flags, offsets)
    # sample 0: +1 missing breaks +1 and +2; sample 1: -2 missing breaks -2 alone
    assert broken.tolist() == [[True, True, False, False], [False, False, False, True]]


def trainer(*extra):
    opt = trainer_options("manydepth", 64, 64, 2, 8, ["--no_matching_augmentation", *extra])
    opt.threads = None
    return Trainer(opt, load_data=False)


def depth_net_inputs(trainer, batch):
    seen = {}

    def hook(module, args):
        seen["lookups"], seen["T"] = args[1], args[3]

    handle = trainer.nets.depth.register_forward_pre_hook(hook)
    try:
        with torch.no_grad():
            trainer.training_step.forward(batch, False, False)
    finally:
        handle.remove()
    return seen


def test_the_trainer_matches_the_next_frame_with_its_own_pose():
    run = trainer("--use_future_frame")
    assert run.config.matching_ids == [1, -1] and run.val_offsets == [1, -1]
    batch = synthetic_batch(run.opt)
    batch[("missing", 1)] = torch.tensor([True, False])  # sample 0 lacks its next frame
    seen = depth_net_inputs(run, batch)
    color = {f: batch[("color_aug", f, 0)] for f in (0, 1, -1)}
    assert seen["lookups"].shape == (2, 2, 3, 64, 64)
    torch.testing.assert_close(seen["lookups"][:, 0], color[1], rtol=0, atol=0)
    torch.testing.assert_close(seen["lookups"][:, 1], color[-1], rtol=0, atol=0)
    with torch.no_grad():
        nxt = run.nets.pose(color[0], color[1], 1)
        previous = run.nets.pose(color[0], color[-1], -1)
    assert (seen["T"][0, 0] == 0).all()  # no next frame: no match, as ManyDepth's zero pose
    torch.testing.assert_close(seen["T"][1, 0], nxt[1])
    torch.testing.assert_close(seen["T"][:, 1], previous)
    assert (nxt[1] - previous[1]).abs().max() > 1e-4

    plain = trainer()
    assert plain.config.matching_ids == [-1] and plain.val_offsets == [-1]
    assert depth_net_inputs(plain, synthetic_batch(plain.opt))["lookups"].shape[1] == 1


def test_the_flag_is_recorded_and_a_resume_cannot_change_it(tmp_path):
    split = tmp_path / "splits" / "synthetic"
    split.mkdir(parents=True)
    for name in ("train_files.txt", "val_files.txt"):
        (split / name).write_text("drive_0001 1 l\n")
    argv = ["--data_path", str(tmp_path), "--split", "synthetic", "--device", "cpu"]
    argv += ["--recipe", "manydepth", "--use_future_frame"]
    config = config_module.TrainConfig.from_options(config_module.parse_options(argv))
    assert config.use_future_frame and config.matching_ids == [1, -1]
    assert config.as_dict()["use_future_frame"] is True
    assert "--use_future_frame" in config.to_argv()
    saved = config.as_dict()
    saved["use_future_frame"] = False
    fixed, _ = config_module.resume_changes(saved, config)
    assert list(fixed) == ["use_future_frame"]


@pytest.mark.parametrize("future", [False, True])
def test_evaluation_reads_and_names_the_next_frame(future):
    assert matching_frames("multi_frame", -2, future) == [0, -1, -2, *([1] if future else [])]
    assert matching_frames("teacher", -1, future) == [0]
    assert disparity_file_tag("multi_frame", -1, future) == ("multi_future" if future else "multi")
    assert ("frame +1" in describe("multi_frame", -1, future)) == future


def test_a_run_with_the_flag_trains_records_it_and_evaluates_with_it(synthetic_data, tmp_path):
    from helpers import SPARSE_DATA, tiny_run

    from mfdgeo.cli.train import main
    from mfdgeo.tasks import evaluation

    data = synthetic_data(**SPARSE_DATA)
    main(tiny_run(data, tmp_path, "f", "--recipe", "manydepth", "--use_future_frame",
                  "--num_epochs", "1"))  # fmt: skip
    weights = tmp_path / "f" / "models" / "weights_0"
    assert json.loads((weights / "opt.json").read_text())["use_future_frame"] is True
    results = {}
    for future in (True, False):
        lines = []
        results[future] = evaluation.evaluate_folder(
            weights, data, "synthetic", use_future_frame=future, log=lines.append, progress=False
        )
        notes = [line for line in lines if "trained with --use_future_frame" in line]
        assert len(notes) == (0 if future else 1), lines
        assert any("and frame +1" in line for line in lines) == future
    assert results[True]["abs_rel"] != results[False]["abs_rel"]
