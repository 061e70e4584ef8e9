"""Synthetic data, the KITTI raw loader and the ground-truth export, on
fixtures written in the real layouts."""

import filecmp
import os
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import mfdgeo.ops as ops
from mfdgeo.data import loading as data
from mfdgeo.data import scene_writer, scenes
from mfdgeo.data.cityscapes import CityscapesEvalDataset, CityscapesTripletDataset
from mfdgeo.data.kitti import KITTIRawDataset, load_dense_depth, read_split
from mfdgeo.data.kitti_format import generate_depth_map, write_calib_file
from mfdgeo.data.transforms import color_jitter, flip_intrinsics

H, W = 64, 208


@pytest.fixture(scope="module")
def dataset_root(synthetic_data, module_tmp):
    # A copy: the ground-truth export writes into it.
    into = module_tmp("synthetic")
    return synthetic_data(into=into, sequences=3, frames=6, width=W, height=H, seed=3)


def split(root, name="train"):
    return os.path.join(root, "splits", "synthetic", f"{name}_files.txt")


@pytest.mark.slow
def test_generator_writes_kitti_raw_and_is_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        scene_writer.generate(
            str(out), sequences=1, frames=3, width=64, height=32, seed=7, progress=False
        )
    drive = "2011_01_01/2011_01_01_drive_0001_sync"
    for rel in (
        f"{drive}/image_02/data/0000000002.png",
        f"{drive}/velodyne_points/data/0000000002.bin",
        f"{drive}/proj_depth/groundtruth/image_02/0000000002.png",
        f"{drive}/dynamic_mask/image_02/0000000002.png",
        f"{drive}/poses.txt",
        "2011_01_01/calib_cam_to_cam.txt",
        "2011_01_01/calib_velo_to_cam.txt",
    ):
        assert (a / rel).is_file(), rel
        assert filecmp.cmp(a / rel, b / rel, shallow=False), rel
    other = tmp_path / "c"
    scene_writer.generate(
        str(other), sequences=1, frames=3, width=64, height=32, seed=8, progress=False
    )
    assert not filecmp.cmp(
        a / f"{drive}/image_02/data/0000000001.png",
        other / f"{drive}/image_02/data/0000000001.png",
        shallow=False,
    )


def test_splits_use_manydepth_lines_with_both_neighbours(dataset_root):
    train, val, test = (read_split(split(dataset_root, n)) for n in ("train", "val", "test"))
    assert len(train) == 4 and len(val) == 4 and len(test) == 4
    assert {f for _, f, _ in train} == {1, 2, 3, 4} and all(s == "l" for _, _, s in train)
    assert {folder for folder, _, _ in test} == {"2011_01_01/2011_01_01_drive_0003_sync"}


def test_lidar_points_reproject_onto_the_dense_depth(dataset_root):
    entries = read_split(split(dataset_root, "test"))
    out = data.export_ground_truth(str(dataset_root), "synthetic", progress=False)
    sparse = np.load(out)["data"]
    assert sparse.shape == (len(entries), H, W)
    for depth, (folder, frame, _) in zip(sparse, entries, strict=True):
        dense = load_dense_depth(
            dataset_root / folder / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png"
        )
        hit = depth > 0
        assert hit.sum() > 500
        # Same pixels (MATLAB's offset undone) and depths to the PNG's 1/256 m.
        assert np.abs(depth[hit] - dense[hit]).max() < 0.01
    dense_out = data.export_ground_truth(str(dataset_root), "synthetic", dense=True, progress=False)
    assert np.load(dense_out)["data"].shape == (len(entries), H, W)


def test_ground_truth_geometry_explains_static_pixels_but_not_moving_ones(dataset_root):
    entries = read_split(split(dataset_root, "train"))
    static_errors, moving_errors = [], []
    for folder, frame, side in entries:
        x = KITTIRawDataset(
            dataset_root, [(folder, frame, side)], H, W, num_scales=1, load_dynamic_mask=True
        )[0]
        poses = np.loadtxt(dataset_root / folder / "poses.txt").reshape(-1, 3, 4)
        to4 = lambda p: np.vstack([p, [0, 0, 0, 1]])  # noqa: E731
        T = torch.tensor(
            np.linalg.inv(to4(poses[frame - 1])) @ to4(poses[frame]), dtype=torch.float32
        )[None]
        depth = torch.from_numpy(
            load_dense_depth(
                dataset_root
                / folder
                / "proj_depth"
                / "groundtruth"
                / "image_02"
                / f"{frame:010d}.png"
            )
        )[None, None]
        warped, valid = ops.backproject_warp(
            x[("color", -1, 0)][None], depth.clamp(min=1e-3), x[("K", 0)][None], T
        )
        error = ops.photometric_error(x[("color", 0, 0)][None], warped)
        has = (depth > 0) & valid
        dynamic = x["dynamic_mask"][None]
        # A static pixel hidden by a moving car in frame -1 is no test of the geometry.
        source = KITTIRawDataset(
            dataset_root, [(folder, frame - 1, side)], H, W, num_scales=1, load_dynamic_mask=True
        )[0]["dynamic_mask"]
        hidden, _ = ops.backproject_warp(
            source[None].float(), depth.clamp(min=1e-3), x[("K", 0)][None], T, padding="zeros"
        )
        has &= hidden == 0
        static_errors.append(error[has & ~dynamic])
        moving_errors.append(error[has & dynamic])
    static, moving = torch.cat(static_errors).mean(), torch.cat(moving_errors)
    assert moving.numel() > 100
    assert static < 0.06 and static < 0.5 * moving.mean()


def test_loader_keys_shapes_and_intrinsics_at_every_scale(dataset_root):
    ds = KITTIRawDataset(
        dataset_root, split(dataset_root), H, W, load_depth=True, load_dynamic_mask=True
    )
    x = ds[0]
    for i in (0, -1, 1):
        for s in range(4):
            assert x[("color", i, s)].shape == (3, H // 2**s, W // 2**s)
            assert x[("color", i, s)].dtype == torch.float32
            assert torch.equal(x[("color_aug", i, s)], x[("color", i, s)])  # no augmentation
        assert not x[("missing", i)]
    for s in range(4):
        w, h = W // 2**s, H // 2**s
        K = x[("K", s)]
        expected = torch.tensor([[0.58 * w, 0, 0.5 * w], [0, 1.92 * h, 0.5 * h], [0, 0, 1]])
        torch.testing.assert_close(K[:3, :3], expected)
        torch.testing.assert_close(K @ x[("inv_K", s)], torch.eye(4), atol=1e-5, rtol=0)
    assert x["depth_gt"].shape == (1, H, W) and (x["depth_gt"] > 0).sum() > 500
    assert x["dynamic_mask"].dtype == torch.bool
    manydepth = KITTIRawDataset(dataset_root, split(dataset_root), 96, 320, intrinsics="manydepth")[
        0
    ]
    torch.testing.assert_close(
        manydepth[("K", 2)][:3, :3],
        torch.tensor([[0.58 * 80, 0, 40], [0, 1.92 * 24, 12], [0, 0, 1]]),
    )


def test_inconsistency_masks_are_read_flipped_and_resized_with_their_image(dataset_root):
    lines = read_split(split(dataset_root))
    g = torch.Generator().manual_seed(0)
    # Stored at half the training resolution, as a stage-3 run at another size would.
    store = {(f, s, k): torch.rand(H // 2, W // 2, generator=g) > 0.5 for f, k, s in lines}
    data = KITTIRawDataset(
        dataset_root, split(dataset_root), H, W, is_train=True, inconsistency_masks=store
    )
    seen = set()
    for i, (folder, frame, side) in enumerate(lines):
        item = data[i]
        expected = store[(folder, side, frame)].repeat_interleave(2, 0).repeat_interleave(2, 1)
        expected = expected.flip(-1) if item["flip"] else expected
        assert torch.equal(item["inconsistency_mask"], expected[None])
        seen.add(bool(item["flip"]))
    assert seen == {True, False}


def test_flip_mirrors_images_and_intrinsics_and_twice_is_identity(dataset_root):
    K = torch.tensor([[100.0, 0, 40.0, 0], [0, 100, 20, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    assert torch.equal(flip_intrinsics(flip_intrinsics(K, 96), 96), K)
    plain = KITTIRawDataset(dataset_root, split(dataset_root), H, W)
    train = KITTIRawDataset(dataset_root, split(dataset_root), H, W, is_train=True)
    flipped = [i for i in range(len(train)) if train[i]["flip"]]
    assert flipped and len(flipped) < len(train)  # both cases occur
    i = flipped[0]
    a, b = plain[i], train[i]
    torch.testing.assert_close(b[("color", 0, 0)], a[("color", 0, 0)].flip(-1))
    torch.testing.assert_close(b[("K", 1)], flip_intrinsics(a[("K", 1)], W // 2))


def test_color_jitter_is_one_draw_per_sample_shared_by_its_frames(dataset_root):
    train = KITTIRawDataset(dataset_root, split(dataset_root), H, W, is_train=True)
    jittered = []
    for epoch in range(3):
        train.set_epoch(epoch)
        jittered += [
            train[i]
            for i in range(len(train))
            if not torch.equal(
                train[i]["color_aug_params"],
                torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64),
            )
        ]
    assert len(jittered) >= 2
    for x in jittered:
        for i in (0, -1, 1):
            for s in (0, 2):
                torch.testing.assert_close(
                    x[("color_aug", i, s)], color_jitter(x[("color", i, s)], x["color_aug_params"])
                )
    assert not torch.equal(jittered[0]["color_aug_params"], jittered[1]["color_aug_params"])
    assert train[0]["color_aug_params"].equal(train[0]["color_aug_params"])  # reproducible


def write_calibration(directory, P=None, velo_R=None):
    f, cx, cy = 100.0, 50.0, 30.0
    P = np.array([[f, 0, cx + 1, 0], [0, f, cy + 1, 0], [0, 0, 1, 0]]) if P is None else P
    write_calib_file(
        directory / "calib_cam_to_cam.txt",
        {"R_rect_00": np.eye(3), "S_rect_02": np.array([100.0, 60.0]), "P_rect_02": P},
    )
    R = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]) if velo_R is None else velo_R
    write_calib_file(directory / "calib_velo_to_cam.txt", {"R": R, "T": np.zeros(3)})


def test_velodyne_projection_of_hand_placed_points(tmp_path):
    write_calibration(tmp_path)
    points = np.array(
        [
            [10.0, 0.0, 0.0, 1],  # straight ahead: camera (0, 0, 10) -> pixel (50, 30)
            [20.0, -2.0, 1.0, 1],  # camera (2, -1, 20) -> (60, 25), depth 20
            [15.0, -1.5, 0.75, 1],  # the same pixel, nearer: the nearest point wins
            [-10.0, 0.0, 0.0, 1],  # behind the velodyne: dropped
            [5.0, -20.0, 0.0, 1],  # outside the image: dropped
        ],
        dtype=np.float32,
    )
    velo = tmp_path / "points.bin"
    points.tofile(velo)
    depth = generate_depth_map(tmp_path, velo)
    assert depth.shape == (60, 100)
    assert depth[30, 50] == pytest.approx(10.0)
    assert depth[25, 60] == pytest.approx(15.0)
    assert (depth > 0).sum() == 2


def test_bad_data_errors_name_the_file(tmp_path, dataset_root):
    bad_split = tmp_path / "split.txt"
    bad_split.write_text("2011_01_01/2011_01_01_drive_0001_sync 3 l\nonly_two_fields 3\n")
    with pytest.raises(ValueError, match=r"split.txt, line 2"):
        read_split(bad_split)
    missing = KITTIRawDataset(
        dataset_root, [("2011_01_01/2011_01_01_drive_0001_sync", 40, "l")], H, W
    )
    with pytest.raises(FileNotFoundError, match="0000000040.png"):
        missing[0]
    copy = tmp_path / "copy"
    shutil.copytree(dataset_root, copy)
    drive = copy / "2011_01_01" / "2011_01_01_drive_0001_sync"
    (drive / "image_02" / "data" / "0000000002.png").write_bytes(b"not a png")
    broken = KITTIRawDataset(copy, [("2011_01_01/2011_01_01_drive_0001_sync", 2, "l")], H, W)
    with pytest.raises(ValueError, match="0000000002.png"):
        broken[0]
    (copy / "2011_01_01" / "calib_cam_to_cam.txt").write_text(
        "calib_time: never\nR_rect_00: 1 0 0 0 1 0 0 0 1\n"
    )
    uncalibrated = KITTIRawDataset(copy, [("2011_01_01/2011_01_01_drive_0001_sync", 4, "l")], H, W)
    with pytest.raises(ValueError, match=r"calib_cam_to_cam.txt lacks .*P_rect_02"):
        uncalibrated[0]


def test_missing_neighbours_are_zeros_and_flagged(dataset_root):
    first = KITTIRawDataset(
        dataset_root, [("2011_01_01/2011_01_01_drive_0001_sync", 0, "l")], H, W
    )[0]
    assert first[("missing", -1)] and not first[("missing", 1)]
    assert first[("color", -1, 0)].abs().sum() == 0 and first[("color", 1, 0)].abs().sum() > 0


def test_generator_output_is_the_same_for_any_number_of_workers_and_resumes(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    scene_writer.generate(
        str(one), sequences=2, frames=3, width=64, height=32, seed=5, progress=False
    )
    scene_writer.generate(
        str(two), sequences=2, frames=3, width=64, height=32, seed=5, progress=False, workers=2
    )
    comparison = filecmp.dircmp(one, two)
    assert not comparison.diff_files and not comparison.left_only and not comparison.right_only
    for drive in ("2011_01_01_drive_0001_sync", "2011_01_01_drive_0002_sync"):
        sub = filecmp.dircmp(
            one / "2011_01_01" / drive / "image_02" / "data",
            two / "2011_01_01" / drive / "image_02" / "data",
        )
        assert not sub.diff_files and len(sub.same_files) == 3
    # Interrupted inside drive 2: its marker never written, a frame missing.
    drive2 = one / "2011_01_01" / "2011_01_01_drive_0002_sync"
    (drive2 / ".complete").unlink()
    (drive2 / "image_02" / "data" / "0000000002.png").unlink()
    finished = (
        one / "2011_01_01" / "2011_01_01_drive_0001_sync" / "image_02" / "data" / "0000000000.png"
    )
    before = finished.stat().st_mtime_ns
    scene_writer.generate(
        str(one), sequences=2, frames=3, width=64, height=32, seed=5, progress=False
    )
    assert finished.stat().st_mtime_ns == before  # finished drives are not redone
    assert filecmp.cmp(
        drive2 / "image_02" / "data" / "0000000002.png",
        two / "2011_01_01" / "2011_01_01_drive_0002_sync" / "image_02" / "data" / "0000000002.png",
        shallow=False,
    )


@pytest.mark.parametrize("layout", scenes.LAYOUTS)
def test_no_car_comes_within_the_cameras_corridor(layout):
    """The camera never drives into a car nor has one right at its lens (the
    first generator put a car 0.5 m ahead of it, which dominated the
    full-image metrics), and the cars are still there: the test rays cast
    from the camera's centre column."""
    kept, nearest = 0, float("inf")
    K = scenes.intrinsics(96, 32)
    for index in range(6):  # the first generator had a car 0.6 m ahead in one of these
        rng = np.random.default_rng([0, index])
        scene = scenes.Scene(rng, 60, 6, scenes.DEFAULT_MOVING[layout], index, layout)
        kept += len(scene.boxes)
        for k in range(0, 60, 4):
            _, depth, moving, _ = scene._cast(k, K, 32, 96, 0.0, 0.0, shade=False)
            ahead = (depth > 0) & moving  # a moving car's pixels, in the central columns
            ahead = ahead.reshape(32, 96)[:, 40:56]
            if ahead.any():
                nearest = min(nearest, float(depth.reshape(32, 96)[:, 40:56][ahead].min()))
        for box in scene.boxes:
            assert scene.clear_of_camera(box)
    assert kept >= 0.95 * 6 * (6 + scenes.DEFAULT_MOVING[layout])  # few draws are dropped
    assert scenes.MIN_GAP <= nearest < 30.0  # cars ahead, none nearer than the gap
    # And the check itself rejects a car parked on the camera's path.
    scene = scenes.Scene(np.random.default_rng(1), 10, 0, 0, 1)
    blocking = scenes.Box(np.array([0.0, scenes.CAMERA_HEIGHT, 5.0]), np.zeros(3), 1, np.ones(3))
    assert not scene.clear_of_camera(blocking)


# --- mfdgeo.data.loading: the one place the tools get their data from ---------------


@pytest.mark.parametrize(
    "kind, png, img_ext, intrinsics",
    [
        ("kitti", False, ".jpg", "manydepth"),
        ("kitti", True, ".png", "manydepth"),
        ("synthetic", False, ".png", "calibration"),
        ("synthetic", True, ".png", "calibration"),
    ],
)
def test_the_dataset_factory_sets_extension_intrinsics_and_options(
    dataset_root, kind, png, img_ext, intrinsics
):
    masks = {("folder", "l", 1): torch.zeros(H, W, dtype=torch.bool)}
    lines = split(dataset_root)
    dataset = data.build_dataset(
        kind,
        dataset_root,
        lines,
        H,
        W,
        frames=(0, -1),
        is_train=True,
        load_depth=True,
        png=png,
        seed=5,
        inconsistency_masks=masks,
        num_scales=2,
    )
    assert type(dataset) is KITTIRawDataset
    assert data.image_format(kind, png) == (img_ext, intrinsics)
    found = (
        dataset.img_ext,
        dataset.intrinsics,
        dataset.frame_idxs,
        dataset.is_train,
        dataset.load_depth,
        dataset.seed,
        dataset.num_scales,
    )
    assert found == (img_ext, intrinsics, (0, -1), True, True, 5, 2)
    assert dataset.inconsistency_masks is masks and dataset.entries == read_split(lines)
    plain = data.build_dataset(kind, dataset_root, lines, H, W)
    found = (plain.num_scales, plain.frame_idxs, plain.is_train, plain.seed, plain.load_depth)
    assert found == (4, (0, -1, 1), False, 0, False)


def test_the_dataset_factory_builds_cityscapes_and_refuses_unknown_kinds(tmp_path):
    lines = [("berlin", "berlin_000123_000019")]
    triplets = data.build_dataset(
        "cityscapes_preprocessed", tmp_path, lines, 192, 512, is_train=True, seed=2
    )
    assert type(triplets) is CityscapesTripletDataset
    assert (triplets.is_train, triplets.seed, triplets.num_scales) == (True, 2, 4)
    test_set = data.build_dataset("cityscapes", tmp_path, lines, 192, 512)
    assert type(test_set) is CityscapesEvalDataset and test_set.num_scales == 1
    with pytest.raises(ValueError, match="'kind' must be one of"):
        data.build_dataset("nuscenes", tmp_path, lines, 192, 512)
    with pytest.raises(ValueError, match="no inconsistency-mask loader"):
        data.build_dataset(
            "cityscapes_preprocessed", tmp_path, lines, 192, 512, inconsistency_masks={}
        )


def test_the_kinds_of_data_are_one_table(tmp_path):
    """Each kind's row says what it has (the trainer and the options ask it,
    not the name); the loaders' tuples and the train command line's choices
    come from it, with the kind given as a DatasetKind member or its value."""
    from mfdgeo.data.kinds import KIND_TABLE, TRAIN_KINDS, DatasetKind, kind_of

    assert data.KINDS == ("kitti", "synthetic", "folder", "cityscapes_preprocessed", "cityscapes")
    assert data.KITTI_KINDS == ("kitti", "synthetic", "folder")
    assert TRAIN_KINDS == ("kitti", "cityscapes_preprocessed", "synthetic", "folder")
    assert set(KIND_TABLE) == set(DatasetKind)
    has = {
        kind.value: (kind.has_ground_truth, kind.crop, kind.has_motion_masks)
        for kind in DatasetKind
    }
    assert has == {
        "kitti": (True, "eigen", True),
        "cityscapes_preprocessed": (False, None, False),
        "synthetic": (True, None, True),
        "cityscapes": (True, "cityscapes", False),
        "folder": (False, None, False),
    }
    assert kind_of("synthetic").has_true_poses and kind_of(DatasetKind.KITTI).kitti_layout
    assert kind_of("cityscapes_preprocessed").triplets
    assert data.image_format(DatasetKind.KITTI, True) == (".png", "manydepth")
    with pytest.raises(ValueError, match="'kind' must be one of"):
        kind_of("nuscenes")
    lines = [("berlin", "berlin_000123_000019")]
    with pytest.raises(ValueError, match="kind 'cityscapes' has no true poses"):
        data.build_dataset(DatasetKind.CITYSCAPES, tmp_path, lines, 192, 512, load_true_poses=True)


def test_split_folders_are_found_under_the_data_before_the_repository(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the repository's splits/ are relative to the working directory
    for root in (tmp_path / "data" / "splits" / "s", tmp_path / "splits" / "s"):
        root.mkdir(parents=True)
    (tmp_path / "splits" / "s" / "train_files.txt").write_text("")
    (tmp_path / "splits" / "s" / "test_files.txt").write_text("")
    assert data.find_split_folder(tmp_path / "data", "s") == data.SPLITS_ROOT / "s"
    (tmp_path / "data" / "splits" / "s" / "train_files.txt").write_text("")
    assert data.find_split_folder(tmp_path / "data", "s") == tmp_path / "data" / "splits" / "s"
    test_folder = data.find_split_folder(tmp_path / "data", "s", "test_files.txt")
    assert test_folder == data.SPLITS_ROOT / "s"
    assert data.find_split_folder(tmp_path / "data", "other") is None
    assert data.split_candidates(tmp_path / "data", "s") == (
        tmp_path / "data" / "splits" / "s",
        data.SPLITS_ROOT / "s",
    )


def test_missing_images_and_partial_motion_masks_are_named(dataset_root, tmp_path):
    entries = read_split(split(dataset_root))
    data.check_images(dataset_root, entries, ".png")
    with pytest.raises(FileNotFoundError, match=r"missing image .*\.jpg of lines.txt$"):
        data.check_images(dataset_root, entries, ".jpg", "lines.txt")
    masks = data.data_motion_masks(dataset_root, entries)
    folder, frame, side = entries[0]
    path = data.kitti_file(dataset_root, "dynamic_mask", entries[0])
    camera = {"l": "image_02", "r": "image_03"}[side]
    assert path == os.path.join(dataset_root, folder, "dynamic_mask", camera, f"{frame:010d}.png")
    assert masks[0].dtype == bool and masks[0].shape == (H, W)
    resized = data.read_motion_mask(path, H // 2, W // 2)
    expected = torch.from_numpy(masks[0])[None, None].float()
    assert torch.equal(resized, F.interpolate(expected, size=(H // 2, W // 2))[0, 0] > 0.5)
    assert data.motion_mask_paths(tmp_path, entries) is None  # data without motion masks
    date = folder.split("/")[0]
    shutil.copytree(dataset_root / date, tmp_path / date)
    os.remove(data.kitti_file(tmp_path, "dynamic_mask", entries[1]))  # one frame without its mask
    with pytest.raises(FileNotFoundError, match="missing dynamic mask"):
        data.data_motion_masks(tmp_path, entries)
    with pytest.raises(FileNotFoundError, match="missing motion mask"):
        data.motion_mask_paths(tmp_path, entries)
