"""mfdgeo.models.load_manydepth / save_manydepth: ManyDepth's weight folders.

The fixture below lists ManyDepth's key names and shapes as facts read from
its networks (ResnetEncoderMatching, Monodepth2's ResnetEncoder on torchvision's
resnet18, DepthDecoder, PoseDecoder built with two frames, BackprojectDepth);
the outputs are compared with the plain-torch transcriptions of
manydepth_reference.py, which read those names directly."""

import math

import pytest
import torch
from helpers import BACKENDS, random_poses
from manydepth_reference import (
    depth_decoder,
    matching_depth_net,
    pose_net,
    resnet_encoder,
    transformation_from_parameters,
)

from mfdgeo.models import (
    MultiFrameDepthNet,
    PoseNet,
    SingleFrameDepthNet,
    load_manydepth,
    save_manydepth,
)

HEIGHT, WIDTH, BINS = 64, 96, 96
DEC_CHANNELS = (16, 32, 64, 128, 256)
ENC_CHANNELS = (64, 64, 128, 256, 512)


def bn(prefix, c):
    keys = {f"{prefix}{n}": (c,) for n in ("weight", "bias", "running_mean", "running_var")}
    return {**keys, f"{prefix}num_batches_tracked": ()}


def resnet18_layers(prefix_of_layer):
    """layer1 .. layer4 of torchvision's resnet18: two BasicBlocks each, a
    1x1 downsample in the first block of layers 2-4."""
    keys, inplanes = {}, 64
    for layer, planes in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"{prefix_of_layer(layer)}{block}."
            keys[f"{p}conv1.weight"] = (planes, inplanes, 3, 3)
            keys.update(bn(f"{p}bn1.", planes))
            keys[f"{p}conv2.weight"] = (planes, planes, 3, 3)
            keys.update(bn(f"{p}bn2.", planes))
            if block == 0 and layer > 1:
                keys[f"{p}downsample.0.weight"] = (planes, inplanes, 1, 1)
                keys.update(bn(f"{p}downsample.1.", planes))
            inplanes = planes
    return keys


def monodepth2_resnet_keys(in_channels):
    """ResnetEncoder: torchvision's resnet18 under ``encoder.``, fc included."""
    keys = {"encoder.conv1.weight": (64, in_channels, 7, 7), **bn("encoder.bn1.", 64)}
    keys.update(resnet18_layers(lambda layer: f"encoder.layer{layer}."))
    return {**keys, "encoder.fc.weight": (1000, 512), "encoder.fc.bias": (1000,)}


def depth_decoder_keys():
    keys = {}
    for k, i in enumerate(range(4, -1, -1)):
        c_in = ENC_CHANNELS[-1] if i == 4 else DEC_CHANNELS[i + 1]
        keys[f"decoder.{2 * k}.conv.conv.weight"] = (DEC_CHANNELS[i], c_in, 3, 3)
        keys[f"decoder.{2 * k}.conv.conv.bias"] = (DEC_CHANNELS[i],)
        skip = ENC_CHANNELS[i - 1] if i > 0 else 0
        keys[f"decoder.{2 * k + 1}.conv.conv.weight"] = (
            DEC_CHANNELS[i],
            DEC_CHANNELS[i] + skip,
            3,
            3,
        )
        keys[f"decoder.{2 * k + 1}.conv.conv.bias"] = (DEC_CHANNELS[i],)
    for j, s in enumerate(range(4)):
        keys[f"decoder.{10 + j}.conv.weight"] = (1, DEC_CHANNELS[s], 3, 3)
        keys[f"decoder.{10 + j}.conv.bias"] = (1,)
    return keys


def manydepth_folder_keys(height=HEIGHT, width=WIDTH, bins=BINS):
    """{file: {key: shape}} of a ManyDepth weights folder."""
    h, w = height // 4, width // 4
    encoder = {"layer0.0.weight": (64, 3, 7, 7), **bn("layer0.1.", 64)}
    encoder.update(resnet18_layers(lambda layer: "layer1.1." if layer == 1 else f"layer{layer}."))
    encoder.update(
        {
            "backprojector.id_coords": (2, h, w),
            "backprojector.ones": (bins, 1, h * w),
            "backprojector.pix_coords": (bins, 3, h * w),
            "prematching_conv.0.weight": (16, 64, 1, 1),
            "prematching_conv.0.bias": (16,),
            "reduce_conv.0.weight": (64, 64 + bins, 3, 3),
            "reduce_conv.0.bias": (64,),
        }
    )
    pose = {"net.0.weight": (256, 512, 1, 1), "net.0.bias": (256,)}
    pose.update({"net.1.weight": (256, 256, 3, 3), "net.1.bias": (256,)})
    pose.update({"net.2.weight": (256, 256, 3, 3), "net.2.bias": (256,)})
    pose.update({"net.3.weight": (12, 256, 1, 1), "net.3.bias": (12,)})
    return {
        "encoder": encoder,
        "depth": depth_decoder_keys(),
        "pose_encoder": monodepth2_resnet_keys(6),
        "pose": pose,
        "mono_encoder": monodepth2_resnet_keys(3),
        "mono_depth": depth_decoder_keys(),
    }


def test_fixture_facts():
    """Counts that follow from ManyDepth's code, independent of the generator:
    torchvision's resnet18 state dict has 122 entries (102 of them in its
    layers), Monodepth2's decoder 28."""
    keys = manydepth_folder_keys()
    assert len(keys["mono_encoder"]) == len(keys["pose_encoder"]) == 122
    assert len(keys["depth"]) == len(keys["mono_depth"]) == 28
    assert len(keys["encoder"]) == 120 + 3 + 2 + 2
    assert keys["encoder"]["layer1.1.0.conv1.weight"] == (64, 64, 3, 3)
    assert keys["encoder"]["layer4.0.downsample.0.weight"] == (512, 256, 1, 1)
    assert keys["depth"]["decoder.7.conv.conv.weight"] == (32, 96, 3, 3)  # 1/2 skip: 32 + 64


def random_value(key, shape, g):
    if key.endswith("num_batches_tracked"):
        return torch.tensor(1000)
    if key.endswith("running_var") or (key.endswith(".weight") and len(shape) == 1):
        return 0.5 + torch.rand(shape, generator=g)
    if key.endswith(("running_mean", ".bias")):
        return 0.1 * torch.randn(shape, generator=g)
    fan_in = math.prod(shape[1:])
    return torch.randn(shape, generator=g) * math.sqrt(2.0 / fan_in)


def write_manydepth_folder(folder, seed=0, teacher=True, min_bin=0.4, max_bin=14.0):
    """Random weights with ManyDepth's names, shapes and metadata, saved as its
    trainer saves them (torch.save of each state dict)."""
    g = torch.Generator().manual_seed(seed)
    folder.mkdir(parents=True, exist_ok=True)
    states = {}
    for file, keys in manydepth_folder_keys().items():
        if not teacher and file.startswith("mono_"):
            continue
        states[file] = {key: random_value(key, shape, g) for key, shape in keys.items()}
    encoder = states["encoder"]
    # BackprojectDepth's grids: np.meshgrid(range(w), range(h), indexing="xy")
    # stacked, then the flattened pixels with a row of ones, once per bin.
    h, w = HEIGHT // 4, WIDTH // 4
    columns, rows = torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32)
    x, y = torch.meshgrid(columns, rows, indexing="xy")
    encoder["backprojector.id_coords"] = torch.stack([x, y])
    encoder["backprojector.ones"] = torch.ones(BINS, 1, h * w)
    pixels = torch.stack([x.flatten(), y.flatten(), torch.ones(h * w)])
    encoder["backprojector.pix_coords"] = pixels[None].repeat(BINS, 1, 1)
    encoder.update(height=HEIGHT, width=WIDTH, min_depth_bin=min_bin, max_depth_bin=max_bin)
    for file, state in states.items():
        torch.save(state, folder / f"{file}.pth")
    return states


def frames(B=2, S=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    current = torch.rand(B, 3, HEIGHT, WIDTH, generator=g)
    lookups = torch.rand(B, S, 3, HEIGHT, WIDTH, generator=g)
    K = torch.tensor([[0.58 * WIDTH, 0, 0.5 * WIDTH], [0, 1.92 * HEIGHT, 0.5 * HEIGHT], [0, 0, 1]])
    poses = random_poses(B, S, g, max_translation=0.5).float()
    return current, lookups, K.expand(B, 3, 3).clone(), poses


@pytest.fixture
def folder(tmp_path):
    write_manydepth_folder(tmp_path / "weights_19")
    return tmp_path / "weights_19"


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_matches_manydepth(folder, backend):
    nets = load_manydepth(folder)
    assert (nets["height"], nets["width"]) == (HEIGHT, WIDTH)
    assert (nets["min_depth_bin"], nets["max_depth_bin"]) == (0.4, 14.0)
    depth = nets["depth"]
    depth.cost_volume_backend = backend
    states = {f: torch.load(folder / f"{f}.pth", weights_only=True) for f in ("encoder", "depth")}
    current, lookups, K, poses = frames(B=3)
    poses[2] = 0  # ManyDepth's missing lookup frame
    with torch.no_grad():
        ours = depth(current, lookups, K, poses, 0.4, 14.0)
        theirs, lowest_disp, confidence = matching_depth_net(
            states["encoder"], states["depth"], current, lookups, poses, K, 0.4, 14.0
        )
    assert confidence[:2].any() and not confidence[2].any()
    assert torch.equal(ours["confidence"][:, 0], confidence)
    torch.testing.assert_close(1 / ours["lowest_cost"][:, 0], lowest_disp, rtol=1e-5, atol=1e-6)
    for s in range(4):
        assert (ours[("disp", s)] - theirs[s]).abs().max() <= 1e-4, s


@pytest.mark.slow
def test_pose_and_teacher_match_manydepth(folder):
    nets = load_manydepth(folder)
    states = {
        f: torch.load(folder / f"{f}.pth", weights_only=True)
        for f in ("pose_encoder", "pose", "mono_encoder", "mono_depth")
    }
    current, lookups, _, _ = frames()
    source = lookups[:, 0]
    with torch.no_grad():
        for offset in (-1, 1):
            ours = nets["pose"](current, source, offset)
            # ManyDepth feeds the frames in temporal order and inverts for earlier ones.
            first, second = (source, current) if offset < 0 else (current, source)
            axis_angle, translation = pose_net(
                states["pose_encoder"], states["pose"], first, second
            )
            theirs = transformation_from_parameters(axis_angle, translation, invert=offset < 0)
            assert translation.abs().max() > 1e-4  # a pose worth comparing
            assert (ours - theirs).abs().max() <= 1e-5
        ours = nets["teacher"](current)
        features = resnet_encoder(current, states["mono_encoder"])
        theirs = depth_decoder(features, states["mono_depth"])
    for s in range(4):
        assert (ours[("disp", s)] - theirs[s]).abs().max() <= 1e-5, s


def test_networks_and_options(folder):
    nets = load_manydepth(folder)
    assert isinstance(nets["depth"], MultiFrameDepthNet) and nets["depth"].fusion is None
    assert nets["depth"].matching == "manydepth" and not nets["depth"].cost_volume_grad
    assert isinstance(nets["pose"], PoseNet)
    assert nets["teacher"].backbone == "resnet18"
    assert not any(m.training for m in (nets["depth"], nets["pose"], nets["teacher"]))
    plain = load_manydepth(folder, compat=False)
    assert plain["depth"].matching == "mfdgeo" and plain["depth"].cost_volume_grad
    for a, b in zip(
        nets["depth"].state_dict().values(), plain["depth"].state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)


def test_missing_teacher_is_none_and_half_a_teacher_is_an_error(tmp_path):
    write_manydepth_folder(tmp_path / "w", teacher=False)
    assert load_manydepth(tmp_path / "w")["teacher"] is None
    write_manydepth_folder(tmp_path / "half")
    (tmp_path / "half" / "mono_depth.pth").unlink()
    with pytest.raises(FileNotFoundError, match="mono_encoder.pth but not its partner"):
        load_manydepth(tmp_path / "half")
    (tmp_path / "half" / "pose.pth").unlink()
    with pytest.raises(FileNotFoundError, match="pose.pth' is missing"):
        load_manydepth(tmp_path / "half")


def test_missing_unexpected_and_misshaped_keys_are_listed(folder):
    depth = torch.load(folder / "depth.pth", weights_only=True)
    del depth["decoder.12.conv.weight"]
    depth["decoder.99.conv.weight"] = torch.zeros(1)
    torch.save(depth, folder / "depth.pth")
    pose = torch.load(folder / "pose.pth", weights_only=True)
    pose["net.1.weight"] = torch.zeros(256, 256, 1, 1)
    torch.save(pose, folder / "pose.pth")
    with pytest.raises(ValueError) as error:
        load_manydepth(folder)
    message = str(error.value)
    assert "missing keys: depth.pth: decoder.12.conv.weight" in message
    assert "unexpected keys: depth.pth: decoder.99.conv.weight" in message
    depth["decoder.12.conv.weight"] = depth.pop("decoder.99.conv.weight").new_zeros(1, 64, 3, 3)
    torch.save(depth, folder / "depth.pth")
    with pytest.raises(
        ValueError, match=r"pose.pth: net.1.weight must have shape \[256, 256, 3, 3\]"
    ):
        load_manydepth(folder)


class NotWeights:
    pass


def test_files_load_weights_only(folder):
    torch.save({"layer0.0.weight": NotWeights()}, folder / "encoder.pth")
    with pytest.raises(ValueError, match="cannot read .*encoder.pth"):
        load_manydepth(folder)
    (folder / "pose.pth").write_bytes(b"truncated")
    (folder / "encoder.pth").unlink()
    with pytest.raises(FileNotFoundError, match="encoder.pth"):
        load_manydepth(folder)


@pytest.mark.slow
def test_save_writes_manydepth_names_and_round_trips(folder, tmp_path):
    nets = load_manydepth(folder)
    out = tmp_path / "saved"
    save_manydepth(
        out,
        nets["depth"],
        nets["pose"],
        nets["teacher"],
        height=HEIGHT,
        width=WIDTH,
        min_depth_bin=0.4,
        max_depth_bin=14.0,
    )
    original = {
        f: torch.load(folder / f"{f}.pth", weights_only=True) for f in manydepth_folder_keys()
    }
    for file, keys in manydepth_folder_keys().items():
        saved = torch.load(out / f"{file}.pth", weights_only=True)
        tensors = {k: tuple(v.shape) for k, v in saved.items() if isinstance(v, torch.Tensor)}
        assert tensors == keys, file
        for key, value in saved.items():
            ignored = key.startswith(("prematching_conv", "encoder.fc"))
            if isinstance(value, torch.Tensor) and not ignored:
                assert torch.equal(value, original[file][key]), (file, key)
    meta = torch.load(out / "encoder.pth", weights_only=True)
    assert (meta["height"], meta["width"], meta["min_depth_bin"], meta["max_depth_bin"]) == (
        HEIGHT,
        WIDTH,
        0.4,
        14.0,
    )
    again = load_manydepth(out)
    current, lookups, K, poses = frames()
    with torch.no_grad():
        a = nets["depth"](current, lookups, K, poses, 0.4, 14.0)[("disp", 0)]
        b = again["depth"](current, lookups, K, poses, 0.4, 14.0)[("disp", 0)]
    assert torch.equal(a, b)


def test_save_a_network_trained_here(tmp_path):
    """A one-frame pose decoder is padded to ManyDepth's two frames; the first
    frame, the only one ManyDepth uses, survives the round trip."""
    torch.manual_seed(0)
    depth = MultiFrameDepthNet(num_depth_bins=BINS, fusion=False).eval()
    pose = PoseNet().eval()
    save_manydepth(
        tmp_path, depth, pose, height=HEIGHT, width=WIDTH, min_depth_bin=0.1, max_depth_bin=10.0
    )
    saved = torch.load(tmp_path / "pose.pth", weights_only=True)
    assert (
        saved["net.3.weight"].shape == (12, 256, 1, 1)
        and saved["net.3.weight"][6:].abs().sum() == 0
    )
    loaded = load_manydepth(tmp_path)
    assert loaded["teacher"] is None
    current, lookups, _, _ = frames()
    with torch.no_grad():
        assert torch.equal(
            pose(current, lookups[:, 0], -1), loaded["pose"](current, lookups[:, 0], -1)
        )
    with pytest.raises(ValueError, match="fusion=False"):
        save_manydepth(
            tmp_path,
            MultiFrameDepthNet(num_depth_bins=8),
            pose,
            height=HEIGHT,
            width=WIDTH,
            min_depth_bin=0.1,
            max_depth_bin=10.0,
        )
    with pytest.raises(ValueError, match="resnet18"):
        save_manydepth(
            tmp_path,
            depth,
            pose,
            SingleFrameDepthNet("hrnet18"),
            height=HEIGHT,
            width=WIDTH,
            min_depth_bin=0.1,
            max_depth_bin=10.0,
        )


def test_backprojection_grids_have_manydepth_values(tmp_path):
    depth = MultiFrameDepthNet(num_depth_bins=4, fusion=False)
    save_manydepth(
        tmp_path, depth, PoseNet(), height=32, width=64, min_depth_bin=0.1, max_depth_bin=10.0
    )
    encoder = torch.load(tmp_path / "encoder.pth", weights_only=True)
    h, w = 8, 16
    pix = encoder["backprojector.pix_coords"]
    assert pix.shape == (4, 3, h * w)
    # Row-major pixels: index 17 is (u, v) = (1, 1); the third row is ones.
    assert pix[2, :, 17].tolist() == [1.0, 1.0, 1.0] and pix[0, :, w - 1].tolist() == [w - 1, 0, 1]
    assert (
        encoder["backprojector.id_coords"][0, 2, 5] == 5
        and encoder["backprojector.id_coords"][1, 2, 5] == 2
    )
