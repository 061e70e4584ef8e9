"""Cityscapes loaders on fixtures written in ManyDepth's layouts."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from mfdgeo import metrics
from mfdgeo.data.cityscapes import (
    CityscapesEvalDataset,
    CityscapesTripletDataset,
    load_cityscapes_gt,
    load_dynamic_mask,
    read_city_split,
)
from mfdgeo.data.transforms import resize


def frames(h, w, count, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(count)]


def test_preprocessed_triplets_split_into_three_frames_with_their_camera(tmp_path):
    city = tmp_path / "aachen"
    city.mkdir()
    parts = frames(384, 1024, 3)
    Image.fromarray(np.concatenate(parts, axis=1)).save(city / "aachen_000000_000019.png")
    (city / "aachen_000000_000019_cam.txt").write_text(
        "1100.0,0.0,512.0,0.0,1050.0,190.0,0.0,0.0,1.0\n"
    )
    split = tmp_path / "train_files.txt"
    split.write_text("aachen aachen_000000_000019\n")
    dataset = CityscapesTripletDataset(tmp_path, split, img_ext=".png")
    x = dataset[0]
    for i, part in zip((-1, 0, 1), parts, strict=True):
        raw = torch.from_numpy(part).permute(2, 0, 1).float() / 255
        torch.testing.assert_close(x[("color", i, 0)], resize(raw, 192, 512).clamp(0, 1))
        assert x[("color", i, 3)].shape == (3, 24, 64)
    K = x[("K", 0)][:3, :3]
    torch.testing.assert_close(
        K, torch.tensor([[1100 / 1024 * 512, 0, 256], [0, 1050 / 384 * 192, 95], [0, 0, 1]])
    )
    # The intrinsics without the images: the item's own K, bit for bit.
    assert torch.equal(dataset.pixel_intrinsics(dataset.normalized_intrinsics_at(0)), x[("K", 0)])


def test_evaluation_frames_crop_the_ego_car_and_read_the_camera_json(tmp_path):
    city, name = "berlin", "berlin_000123_000019"
    current, previous = frames(1024, 2048, 2, seed=1)
    for folder, image, frame in (
        ("leftImg8bit", current, name),
        ("leftImg8bit_sequence", previous, "berlin_000123_000018"),
    ):
        d = tmp_path / folder / "test" / city
        d.mkdir(parents=True)
        Image.fromarray(image).save(d / f"{frame}_leftImg8bit.png")
    cam = tmp_path / "camera_trainvaltest" / "camera" / "test" / city
    cam.mkdir(parents=True)
    (cam / f"{name}_camera.json").write_text(
        json.dumps({"intrinsic": {"fx": 2262.5, "fy": 2265.3, "u0": 1096.9, "v0": 513.1}})
    )
    split = tmp_path / "test_files.txt"
    split.write_text(f"{city} {name}\n")
    dataset = CityscapesEvalDataset(tmp_path, split)
    x = dataset[0]
    assert torch.equal(dataset.pixel_intrinsics(dataset.normalized_intrinsics_at(0)), x[("K", 0)])
    kept = torch.from_numpy(current[:768]).permute(2, 0, 1).float() / 255
    torch.testing.assert_close(x[("color", 0, 0)], resize(kept, 192, 512).clamp(0, 1))
    assert not torch.allclose(x[("color", -1, 0)], x[("color", 0, 0)])
    K = x[("K", 0)]
    assert K[0, 0] == pytest.approx(2262.5 / 2048 * 512) and K[1, 1] == pytest.approx(
        2265.3 / 768 * 192, rel=1e-6
    )
    assert K[1, 2] == pytest.approx(513.1 / 768 * 192, rel=1e-6)
    (cam / f"{name}_camera.json").write_text(json.dumps({"extrinsic": {}}))
    with pytest.raises(ValueError, match="_camera.json lacks intrinsic"):
        CityscapesEvalDataset(tmp_path, split)[0]


def test_ground_truth_and_dynamic_masks_are_cropped_like_the_frames(tmp_path):
    depth = np.arange(1024 * 8, dtype=np.float32).reshape(1024, 8)
    np.save(tmp_path / "007_depth.npy", depth)
    gt = load_cityscapes_gt(tmp_path, 7)
    assert gt.shape == (768, 8) and np.array_equal(gt, depth[:768])
    mask = np.zeros((1024, 8), dtype=np.uint8)
    mask[700:800] = 255
    Image.fromarray(mask).save(tmp_path / "007_mask.png")
    cropped = load_dynamic_mask(tmp_path, 7, gt.shape)
    assert cropped.shape == gt.shape and cropped.sum() == 68 * 8
    with pytest.raises(FileNotFoundError, match="008_depth.npy"):
        load_cityscapes_gt(tmp_path, 8)


def test_cityscapes_evaluation_crop():
    mask = metrics.cityscapes_crop_mask(768, 2048)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (256, 767, 192, 1855)
    gt = np.full((768, 2048), 10.0)
    gt[:256] = 50.0  # outside the crop: must not count
    errors, _ = metrics.evaluate_depth(
        gt, np.full((96, 256), 10.0), crop="cityscapes", median_scaling=False
    )
    assert errors["abs_rel"] == pytest.approx(0.0, abs=1e-9)


def test_split_lines_must_parse(tmp_path):
    split = tmp_path / "bad.txt"
    split.write_text("aachen aachen_000000_000019\naachen\n")
    with pytest.raises(ValueError, match=r"bad.txt, line 2"):
        read_city_split(split)
