"""ImageNet-initialised encoders (--weights_init pretrained), with no network:
checkpoints written here in torchvision's resnet18 and timm's hrnet_w18 key
layouts (random values), loaded by path and from a pre-filled hub cache."""

from __future__ import annotations

import urllib.error

import pytest
import torch

from mfdgeo.engine.networks import Networks, initialise_encoders
from mfdgeo.models import HRNet18Encoder, MultiFrameDepthNet, PoseNet, SingleFrameDepthNet
from mfdgeo.models.pretrained import (
    HRNET18_URL,
    RESNET18_URL,
    hrnet_key_map,
    imagenet_state,
    init_from_imagenet,
)

WIDTHS = (18, 36, 72, 144)


def _bn(prefix, c):
    return [(f"{prefix}.{n}", (c,)) for n in ("weight", "bias", "running_mean", "running_var")] + [
        (f"{prefix}.num_batches_tracked", ())
    ]


def resnet18_keys():
    """(name, shape) of torchvision's resnet18 state dict, fc included."""
    keys = [("conv1.weight", (64, 3, 7, 7)), *_bn("bn1", 64)]
    inplanes = 64
    for layer, planes in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"layer{layer}.{block}"
            keys += [(f"{p}.conv1.weight", (planes, inplanes, 3, 3)), *_bn(f"{p}.bn1", planes)]
            keys += [(f"{p}.conv2.weight", (planes, planes, 3, 3)), *_bn(f"{p}.bn2", planes)]
            if block == 0 and layer > 1:
                keys += [(f"{p}.downsample.0.weight", (planes, inplanes, 1, 1))]
                keys += _bn(f"{p}.downsample.1", planes)
            inplanes = planes
    return keys + [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]


def _conv_bn(prefix, c_in, c_out, k=3):
    return [(f"{prefix}.0.weight", (c_out, c_in, k, k)), *_bn(f"{prefix}.1", c_out)]


def hrnet_w18_keys(head=True):
    """(name, shape) of timm's hrnet_w18 (= the official HRNetV2-W18) state
    dict, written from timm's structure, not from our module."""
    keys = [("conv1.weight", (64, 3, 3, 3)), *_bn("bn1", 64)]
    keys += [("conv2.weight", (64, 64, 3, 3)), *_bn("bn2", 64)]
    inplanes = 64
    for block in range(4):  # layer1: Bottlenecks, the same names in both layouts
        p = f"layer1.{block}"
        keys += [(f"{p}.conv1.weight", (64, inplanes, 1, 1)), *_bn(f"{p}.bn1", 64)]
        keys += [(f"{p}.conv2.weight", (64, 64, 3, 3)), *_bn(f"{p}.bn2", 64)]
        keys += [(f"{p}.conv3.weight", (256, 64, 1, 1)), *_bn(f"{p}.bn3", 256)]
        if block == 0:
            keys += [(f"{p}.downsample.0.weight", (256, 64, 1, 1)), *_bn(f"{p}.downsample.1", 256)]
        inplanes = 256
    keys += _conv_bn("transition1.0", 256, 18) + _conv_bn("transition1.1.0", 256, 36)
    keys += _conv_bn("transition2.2.0", 36, 72) + _conv_bn("transition3.3.0", 72, 144)
    for stage, modules in ((2, 1), (3, 4), (4, 3)):
        widths = WIDTHS[:stage]
        for m in range(modules):
            p = f"stage{stage}.{m}"
            for b, w in enumerate(widths):
                for k in range(4):
                    q = f"{p}.branches.{b}.{k}"
                    keys += [(f"{q}.conv1.weight", (w, w, 3, 3)), *_bn(f"{q}.bn1", w)]
                    keys += [(f"{q}.conv2.weight", (w, w, 3, 3)), *_bn(f"{q}.bn2", w)]
            for i, wi in enumerate(widths):
                for j, wj in enumerate(widths):
                    q = f"{p}.fuse_layers.{i}.{j}"
                    if j > i:
                        keys += _conv_bn(q, wj, wi, 1)
                    for k in range(i - j):
                        last = k == i - j - 1
                        keys += _conv_bn(f"{q}.{k}", wj, wi if last else wj)
    if head:  # a few of the classification head's entries (dropped)
        keys += [("incre_modules.0.0.conv1.weight", (32, 18, 1, 1))]
        keys += [("final_layer.0.weight", (2048, 1024, 1, 1)), ("classifier.weight", (1000, 2048))]
        keys += [("classifier.bias", (1000,))]
    return keys


def fake_checkpoint(keys, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        name: torch.randint(0, 100, shape, generator=g)
        if name.endswith("tracked")
        else torch.randn(shape, generator=g)
        for name, shape in keys
    }


def saved_checkpoint(tmp_path_factory, keys, seed: int, name: str):
    """(path, state) of a fake checkpoint with ``keys`` saved as ``name``."""
    state = fake_checkpoint(keys, seed)
    path = tmp_path_factory.mktemp("weights") / name
    torch.save(state, path)
    return path, state


@pytest.fixture(scope="module")
def resnet_file(tmp_path_factory):
    return saved_checkpoint(tmp_path_factory, resnet18_keys(), 1, "resnet18-f37072fd.pth")


@pytest.fixture(scope="module")
def hrnet_file(tmp_path_factory):
    return saved_checkpoint(tmp_path_factory, hrnet_w18_keys(), 2, "hrnetv2_w18-8cb57bb9.pth")


@pytest.fixture
def no_network(monkeypatch, tmp_path):
    """An empty hub cache in tmp_path; a download raises URLError."""
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    calls = []

    def download(url, *args, **kwargs):
        calls.append(url)
        raise urllib.error.URLError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", download)
    return tmp_path / "hub" / "checkpoints", calls


def networks(teacher="resnet18"):
    return Networks(
        depth=MultiFrameDepthNet(num_depth_bins=4),
        pose=PoseNet(),
        teacher=SingleFrameDepthNet(teacher),
    )


def snapshot(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def assert_resnet_from(encoder, state):
    n = encoder.num_input_images
    for key, value in encoder.state_dict().items():
        expected = state[key]
        if key == "conv1.weight" and n > 1:
            expected = torch.cat([expected] * n, dim=1) / n
        assert torch.equal(value, expected.to(value.dtype)), key


def test_resnet18_file_by_path_fills_every_resnet_encoder(resnet_file, no_network):
    path, state = resnet_file
    nets = networks("resnet18")
    depth_before = snapshot(nets.depth)
    report = initialise_encoders(nets, "pretrained", path)
    assert set(report) == {"depth", "pose", "teacher"}
    assert all(str(path) in line and "resnet18" in line for line in report.values())
    assert no_network[1] == []  # no download tried
    assert_resnet_from(nets.teacher.encoder, state)
    assert_resnet_from(nets.depth.encoder, state)
    assert_resnet_from(nets.pose.encoder, state)
    # The pose encoder's 6-channel conv1: the 3-channel weight repeated, halved.
    conv1 = nets.pose.encoder.conv1.weight
    assert conv1.shape == (64, 6, 7, 7)
    assert torch.equal(conv1[:, :3], state["conv1.weight"] / 2)
    assert torch.equal(conv1[:, 3:], state["conv1.weight"] / 2)
    # The matching encoder: conv1 .. layer4 from the file, its own layers untouched.
    after = nets.depth.state_dict()
    loaded = [k for k in after if not torch.equal(after[k], depth_before[k])]
    assert loaded and all(k.startswith("encoder.") for k in loaded)
    for prefix in ("reduce.", "fusion.", "decoder."):
        own = [k for k in after if k.startswith(prefix)]
        assert own and all(torch.equal(after[k], depth_before[k]) for k in own), prefix
    names = init_from_imagenet(nets.depth, state)
    assert {n.split(".")[1] for n in names} == {
        "conv1",
        "bn1",
        "layer1",
        "layer2",
        "layer3",
        "layer4",
    }


def test_hub_cache_is_read_without_network(resnet_file, hrnet_file, no_network):
    cache, calls = no_network
    cache.mkdir(parents=True)
    (cache / "resnet18-f37072fd.pth").write_bytes(resnet_file[0].read_bytes())
    (cache / "hrnetv2_w18-8cb57bb9.pth").write_bytes(hrnet_file[0].read_bytes())
    nets = networks("hrnet18")
    report = initialise_encoders(nets, "pretrained")
    assert calls == []
    assert str(cache / "hrnetv2_w18-8cb57bb9.pth") in report["teacher"]
    assert str(cache / "resnet18-f37072fd.pth") in report["pose"]
    assert_resnet_from(nets.pose.encoder, resnet_file[1])
    assert_resnet_from(nets.depth.encoder, resnet_file[1])
    teacher, state = nets.teacher.encoder, hrnet_file[1]
    names = hrnet_key_map(teacher)
    for key, value in teacher.state_dict().items():
        assert torch.equal(value, state[names[key]]), key
    assert imagenet_state("resnet18").keys() == resnet_file[1].keys()


def test_hrnet_key_map_is_timms_layout(hrnet_file):
    encoder = HRNet18Encoder()
    names = hrnet_key_map(encoder)
    timm = dict(hrnet_w18_keys(head=False))
    assert sorted(names.values()) == sorted(timm)  # a bijection onto timm's encoder keys
    own = encoder.state_dict()
    assert all(tuple(own[k].shape) == timm[v] for k, v in names.items())
    state = hrnet_file[1]
    init_from_imagenet(encoder, state, "hrnet")
    checks = {
        encoder.conv1[0].weight: "conv1.weight",
        encoder.conv1[1].running_var: "bn1.running_var",
        encoder.conv2[1].weight: "bn2.weight",
        encoder.transitions[0][0][0].weight: "transition1.0.0.weight",
        encoder.transitions[0][1][1].bias: "transition1.1.0.1.bias",
        encoder.transitions[2][3][0].weight: "transition3.3.0.0.weight",
        encoder.stages[1][3].branches[2][3].conv2.weight: "stage3.3.branches.2.3.conv2.weight",
        encoder.stages[2][2].fuse.paths[0][3][1].weight: "stage4.2.fuse_layers.0.3.1.weight",
        encoder.stages[2][2].fuse.paths[3][0][1][0].weight: "stage4.2.fuse_layers.3.0.1.0.weight",
        encoder.stages[2][0].fuse.paths[3][1][1][1].running_mean: (
            "stage4.0.fuse_layers.3.1.1.1.running_mean"
        ),
    }
    for tensor, key in checks.items():
        assert torch.equal(tensor, state[key]), key


def test_partial_file_is_refused_naming_the_missing_keys(resnet_file, hrnet_file, tmp_path):
    state = dict(resnet_file[1])
    del state["layer3.1.bn2.running_var"]
    path = tmp_path / "partial.pth"
    torch.save(state, path)
    nets = networks("resnet18")
    before = snapshot(nets.pose)
    with pytest.raises(ValueError, match=r"missing layer3\.1\.bn2\.running_var \(1\)") as info:
        initialise_encoders(nets, "pretrained", path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    after = nets.pose.state_dict()
    assert all(torch.equal(after[k], before[k]) for k in before)  # nothing copied
    hrnet = {k: v for k, v in hrnet_file[1].items() if not k.startswith("stage4.2.")}
    with pytest.raises(ValueError, match=r"missing stage4\.2\..*in all\)"):
        init_from_imagenet(HRNet18Encoder(), hrnet, "partial hrnet")


def test_wrong_file_is_refused_naming_the_mismatched_keys(resnet_file, tmp_path):
    state = dict(resnet_file[1])
    state["layer2.0.conv1.weight"] = torch.zeros(128, 32, 3, 3)
    path = tmp_path / "wrong.pth"
    torch.save(state, path)
    with pytest.raises(
        ValueError, match=r"other shapes layer2\.0\.conv1\.weight \[128, 32, 3, 3\]"
    ):
        initialise_encoders(networks("resnet18"), "pretrained", path)
    torch.save({"weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="neither torchvision's resnet18 nor timm's hrnet_w18"):
        initialise_encoders(networks("resnet18"), "pretrained", path)


def test_missing_file_without_cache_or_network_is_one_line(no_network, tmp_path):
    cache, calls = no_network
    with pytest.raises(FileNotFoundError) as info:
        initialise_encoders(networks("resnet18"), "pretrained")
    message = str(info.value)
    assert calls == [RESNET18_URL]
    assert "\n" not in message
    for part in ("resnet18-f37072fd.pth", RESNET18_URL, str(cache), "--encoder_weights"):
        assert part in message
    # The HRNet file: its own name and URL.
    with pytest.raises(FileNotFoundError, match="hrnetv2_w18-8cb57bb9.pth"):
        imagenet_state("hrnet18")
    assert calls[-1] == HRNET18_URL
    with pytest.raises(FileNotFoundError, match="--encoder_weights"):
        initialise_encoders(networks("resnet18"), "pretrained", tmp_path / "absent.pth")


def test_scratch_and_bad_options(resnet_file, hrnet_file, no_network):
    nets = networks("resnet18")
    before = snapshot(nets.teacher)
    assert initialise_encoders(nets, "scratch") == {k: "scratch" for k in nets.modules()}
    after = nets.teacher.state_dict()
    assert all(torch.equal(after[k], before[k]) for k in before)
    with pytest.raises(ValueError, match="--weights_init must be one of"):
        initialise_encoders(nets, "imagenet")
    with pytest.raises(ValueError, match="no network uses one"):
        initialise_encoders(nets, "pretrained", [resnet_file[0], hrnet_file[0]])
    with pytest.raises(ValueError, match="two resnet18 files"):
        initialise_encoders(nets, "pretrained", [resnet_file[0], resnet_file[0]])
    # Both files at once, by path, for an HRNet teacher.
    nets = networks("hrnet18")
    report = initialise_encoders(nets, "pretrained", [hrnet_file[0], resnet_file[0]])
    assert str(hrnet_file[0]) in report["teacher"] and str(resnet_file[0]) in report["depth"]
    assert no_network[1] == []


def test_teacher_weights_argument_takes_an_hrnet_file(hrnet_file):
    path, state = hrnet_file
    teacher = SingleFrameDepthNet("hrnet18", weights=path)
    names = hrnet_key_map(teacher.encoder)
    for key, value in teacher.encoder.state_dict().items():
        assert torch.equal(value, state[names[key]]), key


def test_the_trainer_starts_from_the_file_with_weights_init_pretrained(
    resnet_file, no_network, synthetic_data, tmp_path
):
    from helpers import SPARSE_DATA, tiny_run

    from mfdgeo.engine.config import parse_config
    from mfdgeo.engine.trainer import Trainer

    data = synthetic_data(**SPARSE_DATA)
    path, state = resnet_file
    argv = tiny_run(data, tmp_path, "run", "--recipe", "manydepth", "--teacher", "resnet18")
    config = parse_config([*argv, "--weights_init", "pretrained", "--encoder_weights", str(path)])
    nets = Trainer(config, load_data=False).nets
    assert_resnet_from(nets.teacher.encoder, state)
    assert_resnet_from(nets.pose.encoder, state)
    assert torch.equal(nets.depth.encoder.layer4[1].conv2.weight, state["layer4.1.conv2.weight"])
    scratch = Trainer(parse_config(argv), load_data=False).nets
    assert not torch.equal(
        scratch.depth.encoder.layer4[1].conv2.weight, state["layer4.1.conv2.weight"]
    )
