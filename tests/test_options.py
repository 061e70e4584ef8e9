"""mfdgeo.engine.options: ManyDepth's option names and defaults, the recipes, and one
clear line with exit code 2 for every bad option, before training starts."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mfdgeo.engine import config as config_module
from mfdgeo.engine import option_checks, options

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def data(tmp_path):
    """A data folder with its own split files, as the synthetic generator writes."""
    split = tmp_path / "data" / "splits" / "synthetic"
    split.mkdir(parents=True)
    for name in ("train_files.txt", "val_files.txt"):
        (split / name).write_text("drive_0001 1 l\n")
    (tmp_path / "teacher").mkdir()
    return tmp_path


def parse(data, *argv):
    base = ["--data_path", str(data / "data"), "--split", "synthetic", "--device", "cpu"]
    return options.parse_options([*base, *argv])


def error_of(capsys, data, *argv):
    with pytest.raises(SystemExit) as stop:
        parse(data, *argv)
    assert stop.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_defaults_are_manydepths(data):
    """ManyDepth's options.py defaults (facts read from it)."""
    opt = parse(data)
    expected = {
        "model_name": "mdp",
        "height": 192,
        "width": 640,
        "batch_size": 12,
        "learning_rate": 1e-4,
        "num_epochs": 20,
        "scheduler_step_size": 15,
        "freeze_teacher_epoch": 15,
        "freeze_teacher_step": -1,
        "num_depth_bins": 96,
        "depth_binning": "linear",
        "num_matching_frames": 1,
        "use_future_frame": False,
        "pytorch_random_seed": None,
        "log_frequency": 250,
        "save_frequency": 1,
        "min_depth": 0.1,
        "max_depth": 100.0,
        "scales": [0, 1, 2, 3],
        "frame_ids": [0, -1, 1],
        "disparity_smoothness": 1e-3,
        "png": False,
        "disable_automasking": False,
        "no_matching_augmentation": False,
        "dataset": "kitti",
    }
    assert {k: getattr(opt, k) for k in expected} == expected
    assert options.build_parser().parse_args([]).split == "eigen_zhou"


def test_loader_workers_default_to_manydepths_12_without_oversubscribing(data):
    assert [options.default_num_workers(c) for c in (1, 2, 4, 8, 14, 64)] == [0, 0, 2, 6, 12, 12]
    assert parse(data).num_workers == options.default_num_workers()
    assert parse(data, "--num_workers", "3").num_workers == 3


def test_recipes_are_presets_and_the_command_line_wins(data):
    teacher = parse(data)
    assert (teacher.recipe, teacher.teacher, teacher.no_fusion) == ("teacher", "hrnet18", False)
    assert teacher.cost_volume_grad is True
    manydepth = parse(data, "--recipe", "manydepth")
    assert (manydepth.teacher, manydepth.no_fusion, manydepth.cost_volume_grad) == (
        "resnet18",
        True,
        False,
    )
    mixed = parse(data, "--recipe", "manydepth", "--teacher", "hrnet18", "--cost_volume_grad")
    assert (mixed.teacher, mixed.no_fusion, mixed.cost_volume_grad) == ("hrnet18", True, True)
    stage2 = parse(data, "--recipe", "inconsistent", "--mono_weights_folder", str(data / "teacher"))
    assert (stage2.teacher, stage2.no_fusion, stage2.cost_volume_grad) == ("hrnet18", False, True)
    assert parse(data, "--no_cost_volume_grad").cost_volume_grad is False


def test_split_files_come_from_the_data_before_the_repository(data):
    assert option_checks.split_folder(parse(data)) == data / "data" / "splits" / "synthetic"


@pytest.mark.parametrize(
    "argv,names",
    [
        (["--height", "100"], "--height must be a positive multiple of 32, got 100"),
        (["--width", "650"], "--width must be a positive multiple of 32, got 650"),
        (["--batch_size", "0"], "--batch_size must be >= 1"),
        (["--max_steps", "0"], "--max_steps must be >= 1"),
        (["--min_depth", "5", "--max_depth", "1"], "--min_depth and --max_depth"),
        (["--frame_ids", "-1", "1"], "--frame_ids must include 0"),
        (["--scales", "1", "2"], "--scales must include 0"),
        (["--recipe", "manydepth", "--num_matching_frames", "0"], "needs at least one frame"),
        (
            ["--max_depth_bin_scale", "0.5"],
            "_scale must be >= 1 and finite, got 0.5",
        ),
        (
            ["--max_depth_bin_scale", "inf"],
            "_scale must be >= 1 and finite, got inf",
        ),
        (["--max_depth", "inf"], "--max_depth must be positive and finite, got inf"),
        (["--min_depth", "nan"], "--min_depth must be positive and finite, got nan"),
        (["--min_depth", "0"], "--min_depth must be positive and finite, got 0.0"),
        (
            ["--frame_ids", "0"],
            "--frame_ids 0: --recipe teacher's photometric loss needs",
        ),
        (["--recipe", "manydepth", "--frame_ids", "0"], "--recipe manydepth's photometric loss"),
        (["--resume", "--overwrite"], "--resume continues the run folder's run, --overwrite"),
        (
            ["--height", "16000", "--width", "16000"],
            "--height 16000 --width 16000: the first layer's activations alone need about 197 GB",
        ),
        (
            ["--recipe", "manydepth", "--num_depth_bins", "2000000"],
            "--num_depth_bins 2000000: the cost volume alone needs about 737 GB",
        ),
        (["--num_val_images", "-1"], "--num_val_images must be >= 0"),
        (["--sync_bn", "--device", "cpu"], "--sync_bn needs --device cuda"),
        (["--recipe", "inconsistent"], "--mono_weights_folder is required"),
        (["--unfreeze_teacher_epoch", "3"], "--unfreeze_teacher_epoch (3) must come after"),
        (["--load_weights_folder", "/no/such/weights"], "--load_weights_folder: no such folder"),
        (["--split", "no_such_split"], "--split no_such_split: no train_files.txt in"),
        (["--recipe", "final"], "--recipe final needs stage 3's masks"),
        (["--recipe", "final", "--inconsistency_masks", "/no/such"], "no such folder /no/such"),
        (["--dataset", "nuscenes"], "argument --dataset: invalid choice"),
        (["--no_such_option"], "unrecognized arguments: --no_such_option"),
        (["--scheduler_step_size", "0"], "--scheduler_step_size must be >= 1 (epochs), got 0"),
        (["--learning_rate", "-1"], "--learning_rate must be positive and finite, got -1.0"),
        (["--learning_rate", "0"], "--learning_rate must be positive and finite, got 0.0"),
        (["--learning_rate", "inf"], "--learning_rate must be positive and finite, got inf"),
        (["--learning_rate", "nan"], "--learning_rate must be positive and finite, got nan"),
        (["--disparity_smoothness", "nan"], "--disparity_smoothness must be >= 0 and finite"),
        (["--disparity_smoothness=-1e-3"], "--disparity_smoothness must be >= 0 and finite"),
        (["--freeze_teacher_step", "-2"], "--freeze_teacher_step must be >= 0, or -1 for never"),
    ],
)
def test_bad_options_give_one_line_and_exit_2(capsys, data, argv, names):
    line = error_of(capsys, data, *argv)
    assert line.startswith("python -m mfdgeo.cli.train: error: ")
    assert names in line


def test_a_log_dir_that_is_a_file_is_named(capsys, data, tmp_path):
    (tmp_path / "runs").write_text("not a folder")
    line = error_of(capsys, data, "--log_dir", str(tmp_path / "runs"))
    assert line.endswith(f"error: --log_dir: {tmp_path / 'runs'} is a file, not a folder")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "mdp").write_text("")
    line = error_of(capsys, data, "--log_dir", str(tmp_path / "logs"), "--model_name", "mdp")
    assert line.endswith(
        f"error: --model_name: {tmp_path / 'logs' / 'mdp'} is a file, not a folder"
    )


def test_missing_files_are_named(capsys, data):
    (data / "data" / "splits" / "synthetic" / "val_files.txt").unlink()
    assert "missing file" in error_of(capsys, data) and "val_files.txt" in error_of(capsys, data)
    line = error_of(capsys, data, "--data_path", str(data / "nowhere"))
    assert "--data_path: no such folder" in line


def test_cuda_without_a_device_is_refused(capsys, data, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    line = error_of(capsys, data, "--device", "cuda")
    assert "--device cuda was requested but torch sees no CUDA device" in line
    assert parse(data).device == "cpu"
    opt = options.apply_recipe(options.build_parser().parse_args([]))
    assert opt.device == "cpu"  # the default follows torch.cuda.is_available()


def test_the_command_line_reports_a_bad_option_in_one_line():
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            "from mfdgeo.engine import options; options.parse_options()",
            "--height",
            "100",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "python -m mfdgeo.cli.train: error: --height must be a positive multiple of 32, got 100"
    ]


def test_the_typed_config_has_one_field_per_option(data):
    """TrainConfig and the parser name the same options, and the config holds
    the parsed values with the recipe applied (lists as tuples)."""
    from dataclasses import fields

    from mfdgeo.engine.config import TrainConfig

    dests = {a.dest for a in options.build_parser()._actions if a.dest != "help"}
    assert {f.name for f in fields(TrainConfig)} == dests
    opt = parse(data, "--recipe", "manydepth")
    config = TrainConfig.from_options(opt)
    assert config.no_fusion is True and config.matching == "manydepth"
    assert config.scales == (0, 1, 2, 3) and config.as_dict()["scales"] == [0, 1, 2, 3]
    assert config.spec.multi_frame and config.matching_ids == [-1]
    with pytest.raises(ValueError, match="missing options"):
        TrainConfig.from_options({"recipe": "teacher"})


@pytest.mark.parametrize("recipe", ["teacher", "manydepth", "inconsistent", "final"])
def test_a_config_round_trips_through_its_command_line(data, recipe):
    """to_argv(config) parses back to the same config, with every switch
    flipped from the recipe's value and every value changed."""
    extra = {
        "inconsistent": ["--mono_weights_folder", str(data / "teacher")],
        "final": ["--no_inconsistency_mask"],
    }.get(recipe, [])
    config = config_module.parse_config(
        [
            "--data_path",
            str(data / "data"),
            "--split",
            "synthetic",
            "--device",
            "cpu",
            "--recipe",
            recipe,
            *extra,
        ]
    )
    assert config_module.parse_config(config.to_argv()) == config
    changed = config.replace(
        no_fusion=not config.no_fusion,
        cost_volume_grad=not config.cost_volume_grad,
        png=True,
        height=96,
        learning_rate=3e-5,
        scales=(0, 2),
        frame_ids=(0, -1),
        models_to_load=("pose",),
        val_steps=7,
        freeze_teacher_epoch=-1,
        threads=1,
        stage2_augmented="distill",
        max_depth_bin_scale=4.0,
        max_steps=3,
        no_ssim=True,
        no_cuda=True,
        weights_init="pretrained",
        encoder_weights=(str(data / "imagenet.pth"), str(data / "hrnet.pth")),
    )
    (data / "imagenet.pth").write_bytes(b"weights")
    (data / "hrnet.pth").write_bytes(b"weights")
    assert config_module.parse_config(changed.to_argv()) == changed
    with pytest.raises(ValueError, match="unknown option 'nope'"):
        options.to_argv({"nope": 1})


def test_recipes_are_one_table():
    """Every recipe's behaviour is a field of its row: the options, the
    networks, the checkpoints and the trainer read it."""
    from mfdgeo.engine import recipes

    table = recipes.RECIPES
    assert sorted(table) == sorted(
        options.build_parser()._option_string_actions["--recipe"].choices
    )
    assert [r for r in table if table[r].multi_frame] == ["manydepth", "inconsistent", "final"]
    assert (
        table["inconsistent"].teacher == recipes.FROZEN and table["teacher"].pose == recipes.ALWAYS
    )
    assert [r for r in table if table[r].reads_masks] == ["final"]
    for recipe in table.values():
        assert callable(recipe.objective_fn())
    with pytest.raises(ValueError, match="--recipe must be one of final, inconsistent"):
        recipes.get_recipe("stage5")


# --- ManyDepth's flags of issue 21 ---------------------------------------------


def test_manydepths_model_flags_parse_into_the_config(data):
    config = config_module.TrainConfig.from_options(parse(data))
    assert (config.num_layers, config.weights_init, config.encoder_weights) == (18, "scratch", None)
    assert not config.no_ssim and not config.loss.no_ssim and not config.no_cuda
    (data / "resnet18.pth").write_bytes(b"weights")
    config = config_module.TrainConfig.from_options(
        parse(
            data,
            "--num_layers", "18", "--weights_init", "pretrained",
            "--encoder_weights", str(data / "resnet18.pth"), "--no_ssim",
        )
    )  # fmt: skip
    assert config.weights_init == "pretrained"
    assert config.encoder_weights == (str(data / "resnet18.pth"),)
    assert config.no_ssim and config.loss.no_ssim
    assert config_module.TrainConfig.from_options(parse(data, "--weights_init", "pretrained"))


def test_no_cuda_trains_on_the_cpu(data, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    base = ["--data_path", str(data / "data"), "--split", "synthetic"]
    assert options.parse_options(base).device == "cuda"
    opt = options.parse_options([*base, "--no_cuda"])
    assert opt.device == "cpu" and opt.no_cuda
    assert options.parse_options([*base, "--no_cuda", "--device", "cpu"]).device == "cpu"


@pytest.mark.parametrize(
    "argv, line",
    [
        (
            ["--num_layers", "50"],
            "--num_layers 50 is not supported: only 18 (ResNet-18 encoders; ResNet-50 would "
            "need a bottleneck ResNet, which is not built here)",
        ),
        (["--num_layers", "34"], "--num_layers 34 is not supported: only 18"),
        (
            ["--no_cuda", "--device", "cuda"],
            "--no_cuda (train on the CPU) contradicts --device cuda",
        ),
        (["--weights_init", "imagenet"], "argument --weights_init: invalid choice: 'imagenet'"),
        (
            ["--weights_init", "pretrained", "--encoder_weights", "/no/such.pth"],
            "--encoder_weights: no such file /no/such.pth",
        ),
    ],
)
def test_manydepths_flags_are_refused_in_one_line(capsys, data, argv, line):
    found = error_of(capsys, data, *argv)
    assert found.startswith("python -m mfdgeo.cli.train: error: ")
    assert line in found


def test_encoder_weights_need_pretrained(capsys, data):
    (data / "resnet18.pth").write_bytes(b"weights")
    line = error_of(capsys, data, "--encoder_weights", str(data / "resnet18.pth"))
    assert line.endswith("--encoder_weights is read only with --weights_init pretrained")


def test_help_groups_the_options_and_shows_every_default(capsys):
    with pytest.raises(SystemExit) as stop:
        options.parse_options(["--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    for group in ("data:", "networks and the cost volume:", "method (the recipe and the loss):",
                  "schedule:", "initial weights, checkpoints, validation and logs:",
                  "system and speed:"):  # fmt: skip
        assert "\n" + group + "\n" in text, group
    parser = options.build_parser()
    for action in parser._actions:
        if action.dest == "help":
            continue
        assert action.help, action.dest  # every option says what it is
        if action.nargs != 0:  # switches are off unless given
            formatted = parser.formatter_class("p")._get_help_string(action)
            assert "default" in formatted.lower(), action.dest
    assert "(default: scratch; ManyDepth's default is pretrained" in " ".join(text.split())


def tiny_step(no_ssim: bool):
    """A 2 x 3 x 8 x 8 step whose poses are the identity: each source warps
    onto itself, so the photometric error compares the target and the source."""
    from mfdgeo.engine.objectives import StepOutputs

    g = torch.Generator().manual_seed(3)
    target = torch.rand(2, 3, 8, 8, generator=g)
    sources = {f: torch.rand(2, 3, 8, 8, generator=g) for f in (-1, 1)}
    K = torch.eye(4).repeat(2, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 10.0, 10.0, 3.5, 3.5
    depth = torch.full((2, 1, 8, 8), 2.0)
    return StepOutputs(
        target=target,
        colors={0: target},
        sources=sources,
        poses={f: torch.eye(4).repeat(2, 1, 1) for f in sources},
        K=K,
        teacher_disps={0: 1 / depth},
        teacher_depths={0: depth},
        identity=None,
        teacher_trains=False,
        no_ssim=no_ssim,
    )


def test_no_ssim_makes_the_photometric_error_the_l1(data):
    """ManyDepth's --no_ssim: reprojection_loss = mean over the channels of
    |target - reconstructed|; the default keeps Monodepth2's 0.85 SSIM + 0.15 L1."""
    from mfdgeo.engine.objectives import identity_errors, teacher_terms
    from mfdgeo.losses import reprojection_error

    config = config_module.TrainConfig.from_options(parse(data, "--no_ssim"))
    step = tiny_step(no_ssim=config.loss.no_ssim)
    l1 = torch.stack([(step.target - s).abs().mean(1) for s in step.sources.values()], 1)
    got = teacher_terms(step, 0, monodepth2=True)["teacher_photometric"]
    torch.testing.assert_close(got, l1.min(1, keepdim=True).values, atol=1e-6, rtol=1e-5)
    # The automask's identity errors are made alike.
    noiseless = identity_errors(step.target, step.sources, no_ssim=True) - l1
    assert noiseless.abs().max() < 1e-4  # Monodepth2's 1e-5 tie-breaking noise

    default = config_module.TrainConfig.from_options(parse(data))
    step = tiny_step(no_ssim=default.loss.no_ssim)
    pe = torch.cat([reprojection_error(step.target, s, 0.85) for s in step.sources.values()], 1)
    got = teacher_terms(step, 0, monodepth2=True)["teacher_photometric"]
    torch.testing.assert_close(got, pe.min(1, keepdim=True).values, atol=1e-6, rtol=1e-5)
    assert (got - l1.min(1, keepdim=True).values).abs().max() > 1e-3


def test_a_resumed_run_compares_its_encoder_weights_resolved(data):
    (data / "resnet18.pth").write_bytes(b"weights")
    config = config_module.TrainConfig.from_options(
        parse(data, "--weights_init", "pretrained", "--encoder_weights", str(data / "resnet18.pth"))
    )
    saved = config.as_dict()
    saved["encoder_weights"] = [str(data / "data" / ".." / "resnet18.pth")]
    assert config_module.resume_changes(saved, config) == ({}, {})
    saved["encoder_weights"] = [str(data / "other.pth")]
    fixed, _ = config_module.resume_changes(saved, config)
    assert list(fixed) == ["encoder_weights"]
    saved.update(encoder_weights=None, no_cuda=True)
    fixed, applied = config_module.resume_changes(saved, config)
    assert list(fixed) == ["encoder_weights"] and list(applied) == ["no_cuda"]


def test_matching_poses_truth_needs_synthetic_data(capsys, data):
    line = error_of(capsys, data, "--dataset", "kitti", "--matching_poses", "truth")
    assert line.endswith("--matching_poses truth needs --dataset synthetic (its drives' "
                         "poses.txt), got --dataset kitti")  # fmt: skip
    assert parse(data, "--dataset", "synthetic", "--matching_poses", "truth").matching_poses == (
        "truth"
    )


def test_every_float_option_has_bounds_in_the_one_table():
    floats = {action.dest for action in options.build_parser()._actions if action.type is float}
    assert floats == set(option_checks.FLOAT_BOUNDS)


def test_the_memory_check_refuses_only_what_cannot_fit(data):
    opt = parse(data, "--recipe", "manydepth")  # B 12, 96 bins at 640 x 192
    # The cost volume: 12 x 96 x 48 x 160 x 4 bytes = 35.4 MB; activations 94.4 MB.
    assert option_checks.memory_problems(opt, available=95_000_000) == []
    assert option_checks.memory_problems(opt, available=90_000_000)[0].startswith(
        "--height 192 --width 640: the first layer's activations alone need about 0.1 GB"
    )
    only_volume = option_checks.memory_problems(
        parse(data, "--recipe", "manydepth", "--batch_size", "1"), available=2_000_000
    )
    assert [line.split(":")[0] for line in only_volume] == [
        "--height 192 --width 640",
        "--num_depth_bins 96",
    ]


# --- typed options (issue 30) ----------------------------------------------------


def test_enumerated_options_are_str_enums_that_travel_as_their_values(data):
    """The config holds each enumerated option's member; the parser's choices
    are its values in the same order; as_dict (opt.json, the resume file)
    holds plain str values that torch.load(weights_only=True) reads back; a
    member compares, hashes, formats and serialises as its value."""
    import io
    import json
    from dataclasses import fields

    from mfdgeo.data.kinds import TRAIN_KINDS
    from mfdgeo.engine.choices import Choice, Precision

    config = config_module.parse_config(
        ["--data_path", str(data / "data"), "--split", "synthetic", "--device", "cpu"]
    )
    actions = options.build_parser()._option_string_actions
    typed = {f.name: getattr(config, f.name) for f in fields(config)}
    typed = {name: value for name, value in typed.items() if isinstance(value, Choice)}
    assert sorted(typed) == sorted(
        "dataset teacher matching depth_binning matching_poses weights_init stage2_augmented "
        "precision adam non_finite".split()
    )
    for name, value in typed.items():
        expected = TRAIN_KINDS if name == "dataset" else type(value).choices()
        assert actions[f"--{name}"].choices == expected, name
        assert type(config.as_dict()[name]) is str and config.as_dict()[name] == value
    buffer = io.BytesIO()
    torch.save({"options": config.as_dict()}, buffer)
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["options"] == config.as_dict()
    member = Precision.BFLOAT16
    assert member == "bfloat16" and {"bfloat16": 1}[member] == 1 and member in {"bfloat16"}
    help_text = "%(default)s" % {"default": member}  # noqa: UP031 (argparse's --help)
    assert (str(member), f"{member}", f"{member:>9}", help_text) == (
        "bfloat16",
        "bfloat16",
        " bfloat16",
        "bfloat16",
    )
    assert json.dumps({"precision": member}) == '{"precision": "bfloat16"}'
    assert config_module.TrainConfig.from_options(config.as_dict()) == config
    with pytest.raises(ValueError, match="--precision must be one of float32, bfloat16"):
        config_module.TrainConfig.from_options({**config.as_dict(), "precision": "float16"})


def test_the_namespace_and_the_recipes_defaults_stay_plain(data):
    from mfdgeo.engine import recipes
    from mfdgeo.engine.choices import TrainingPolicy

    opt = parse(data, "--recipe", "manydepth")
    assert type(opt.teacher) is str and type(opt.matching) is str
    assert (opt.teacher, opt.matching) == ("resnet18", "manydepth")
    assert recipes.TRAINING_POLICIES == ("always", "schedule", "frozen")
    assert all(isinstance(r.teacher, TrainingPolicy) for r in recipes.RECIPES.values())
    with pytest.raises(ValueError, match="unknown training policy 'sometimes'"):
        recipes.Recipe("x", "", multi_frame=False, objective="o", pose="sometimes")


def test_depth_modes_parse_every_spelling():
    from mfdgeo.engine.choices import DepthMode, Mode
    from mfdgeo.engine.networks import MODES, VARIANTS, mode_flags

    assert MODES == DepthMode.choices() and VARIANTS == (
        "zero_cost_volume",
        "static_camera",
        "lowest_cost",
    )
    assert Mode.parse("teacher").teacher and Mode.parse("teacher").flags == {"teacher"}
    assert Mode.parse("multi_frame") == Mode() and mode_flags("multi_frame") == frozenset()
    both = Mode.parse("static_camera+zero_cost_volume")
    assert both == Mode.parse("zero_cost_volume+static_camera")
    assert str(both) == "static_camera+zero_cost_volume" and "static_camera" in both
    assert str(Mode(variants={"lowest_cost", "zero_cost_volume"})) == (
        "zero_cost_volume+lowest_cost"
    )
    assert mode_flags(both) == {"zero_cost_volume", "static_camera"}
    for bad in ("teacher+static_camera", "multi_frame+lowest_cost", "mono", "", None):
        with pytest.raises(ValueError, match="iter_depth: argument 'mode' must be one of"):
            Mode.parse(bad, "iter_depth")


def test_the_architecture_is_one_typed_value(data):
    from helpers import architecture_options

    from mfdgeo.engine.choices import DepthBinning, Teacher
    from mfdgeo.engine.networks import ARCHITECTURE, Architecture, architecture

    config = config_module.parse_config(
        [
            *("--data_path", str(data / "data"), "--split", "synthetic", "--device", "cpu"),
            *("--recipe", "manydepth"),
        ]
    )
    arch = Architecture.from_options(config)
    assert arch == Architecture.from_options(config.as_dict()) == Architecture.from_config(config)
    assert arch.teacher is Teacher.RESNET18 and arch.teacher_scales == (0, 1, 2, 3)
    assert tuple(arch.as_dict()) == ARCHITECTURE and arch.as_dict() == architecture(
        config.as_dict()
    )
    # An opt.json of before --depth_binning, --max_depth_bin_scale and --matching.
    old = {k: v for k, v in architecture_options().items() if k != "matching"}
    arch = Architecture.from_options(old)
    assert (arch.depth_binning, arch.max_depth_bin_scale, arch.matching) == (
        DepthBinning.LINEAR,
        1.0,
        "mfdgeo",
    )
    with pytest.raises(KeyError, match="num_depth_bins"):
        Architecture.from_options({k: v for k, v in old.items() if k != "num_depth_bins"})
    teacher = {k: v for k, v in old.items() if k not in ("num_depth_bins", "no_fusion")}
    assert not Architecture.from_options({**teacher, "recipe": "teacher"}).multi_frame


def test_no_function_of_the_options_is_over_120_lines():
    import ast

    tree = ast.parse((ROOT / "mfdgeo" / "engine" / "options.py").read_text())
    functions = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)]
    assert {
        n.name: n.end_lineno - n.lineno + 1 for n in functions if n.end_lineno - n.lineno >= 120
    } == {}
