"""The networks: shapes, parameter names and counts, gradients, backends."""

import pytest
import torch

from mfdgeo.models import (
    DepthDecoder,
    HRNet18Encoder,
    MultiFrameDepthNet,
    PoseNet,
    ResNet18Encoder,
    SingleFrameDepthNet,
)


def intrinsics(B, H, W):
    return torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]]).expand(B, 3, 3)


def forward_motion(B, S=1):
    T = torch.eye(4).repeat(B, S, 1, 1)
    T[..., 2, 3] = 0.6  # the source is the previous frame: its camera 0.6 m behind
    T[..., 0, 3] = 0.02
    return T


def torchvision_resnet18_keys():
    """(name, shape) of every entry of torchvision's resnet18 state dict."""
    keys = [("conv1.weight", (64, 3, 7, 7))]

    def bn(prefix, c):
        return [
            (f"{prefix}.{n}", (c,)) for n in ("weight", "bias", "running_mean", "running_var")
        ] + [(f"{prefix}.num_batches_tracked", ())]

    keys += bn("bn1", 64)
    inplanes = 64
    for layer, planes in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"layer{layer}.{block}"
            keys += [(f"{p}.conv1.weight", (planes, inplanes, 3, 3))] + bn(f"{p}.bn1", planes)
            keys += [(f"{p}.conv2.weight", (planes, planes, 3, 3))] + bn(f"{p}.bn2", planes)
            if block == 0 and layer > 1:
                keys += [(f"{p}.downsample.0.weight", (planes, inplanes, 1, 1))]
                keys += bn(f"{p}.downsample.1", planes)
            inplanes = planes
    return keys + [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]


def fake_torchvision_checkpoint():
    g = torch.Generator().manual_seed(0)
    return {
        name: torch.randint(0, 100, shape, generator=g)
        if name.endswith("tracked")
        else torch.randn(shape, generator=g)
        for name, shape in torchvision_resnet18_keys()
    }


def test_resnet18_matches_torchvision_names_shapes_and_count(tmp_path):
    encoder = ResNet18Encoder()
    expected = {
        name: shape for name, shape in torchvision_resnet18_keys() if not name.startswith("fc.")
    }
    assert {k: tuple(v.shape) for k, v in encoder.state_dict().items()} == expected
    assert sum(p.numel() for p in encoder.parameters()) == 11_176_512
    checkpoint = fake_torchvision_checkpoint()
    path = tmp_path / "resnet18.pth"
    torch.save(checkpoint, path)
    loaded = ResNet18Encoder(weights=path)
    assert torch.equal(
        loaded.layer3[0].downsample[0].weight, checkpoint["layer3.0.downsample.0.weight"]
    )
    assert torch.equal(loaded.bn1.running_var, checkpoint["bn1.running_var"])
    # The pose encoder's two stacked frames: conv1 repeated and halved.
    pose_encoder = ResNet18Encoder(num_input_images=2)
    pose_encoder.load_pretrained(checkpoint)
    assert pose_encoder.conv1.weight.shape == (64, 6, 7, 7)
    torch.testing.assert_close(pose_encoder.conv1.weight[:, :3], checkpoint["conv1.weight"] / 2)
    torch.testing.assert_close(pose_encoder.conv1.weight[:, 3:], checkpoint["conv1.weight"] / 2)


def test_encoder_normalises_its_input():
    encoder = ResNet18Encoder().eval()
    x = torch.rand(1, 3, 64, 96)
    manual = encoder.relu(encoder.bn1(encoder.conv1((x - 0.45) / 0.225)))
    torch.testing.assert_close(encoder(x)[0], manual)


@pytest.mark.slow
@pytest.mark.parametrize("H,W", [(192, 640), (128, 416)])
def test_output_shapes(H, W):
    B = 1
    image = torch.rand(B, 3, H, W)
    with torch.no_grad():
        out = MultiFrameDepthNet().eval()(
            image, image[:, None], intrinsics(B, H, W), forward_motion(B), 0.1, 10.0
        )
        for s in range(4):
            assert out[("disp", s)].shape == (B, 1, H // 2**s, W // 2**s)
        assert out["lowest_cost"].shape == (B, 1, H // 4, W // 4)
        assert (
            out["confidence"].shape == (B, 1, H // 4, W // 4)
            and out["confidence"].dtype == torch.bool
        )
        teacher = SingleFrameDepthNet("hrnet18").eval()(image)
        assert list(teacher) == [("disp", 0)] and teacher[("disp", 0)].shape == (B, 1, H, W)
        resnet_teacher = SingleFrameDepthNet("resnet18").eval()(image)
        assert sorted(s for _, s in resnet_teacher) == [0, 1, 2, 3]
        features = HRNet18Encoder().eval()(image)
        assert [f.shape[1] for f in features] == [64, 18, 36, 72, 144]
        assert [f.shape[-1] for f in features] == [W // 2**k for k in range(1, 6)]
        assert PoseNet().eval()(image, image, -1).shape == (B, 4, 4)


def test_sizes_not_divisible_by_32_are_rejected():
    image = torch.rand(1, 3, 100, 200)
    for net in (ResNet18Encoder(), HRNet18Encoder()):
        with pytest.raises(ValueError, match="divisible by 32"):
            net(image)
    with pytest.raises(ValueError, match="divisible by 32"):
        MultiFrameDepthNet()(image, image, intrinsics(1, 100, 200), forward_motion(1), 0.1, 10.0)


def small_inputs(B=2, S=1, H=64, W=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, 3, H, W, generator=g)
    sources = torch.rand(B, S, 3, H, W, generator=g)
    return target, sources, intrinsics(B, H, W), forward_motion(B, S)


def test_every_parameter_gets_a_gradient_from_the_finest_disparity():
    torch.manual_seed(0)
    net = MultiFrameDepthNet(num_depth_bins=16)
    target, sources, K, T = small_inputs()
    out = net(target, sources, K, T, 0.5, 20.0)
    out[("disp", 0)].mean().backward()
    coarse_heads = {f"decoder.dispconv.{s}" for s in ("1", "2", "3")}
    for name, param in net.named_parameters():
        if any(name.startswith(h) for h in coarse_heads):
            assert param.grad is None, name  # they only make the coarser outputs
            continue
        assert param.grad is not None and param.grad.abs().sum() > 0, name


@pytest.mark.slow
def test_fusion_learns_through_the_depth_path_without_cost_volume_gradients():
    """F_ms feeds the reduce convolution, so the fusion block learns even when
    the cost volume is built without gradients (ManyDepth's choice); only then
    do the source frames get no gradient."""
    target, sources, K, T = small_inputs()
    for grad_on in (True, False):
        torch.manual_seed(0)
        net = MultiFrameDepthNet(num_depth_bins=16, cost_volume_grad=grad_on)
        leaf = sources.clone().requires_grad_()
        net(target, leaf, K, T, 0.5, 20.0)[("disp", 0)].mean().backward()
        fusion = list(net.fusion.named_parameters())
        assert len(fusion) == 21
        for name, param in fusion:
            assert param.grad is not None and param.grad.abs().sum() > 0, (grad_on, name)
        if grad_on:
            assert leaf.grad is not None and leaf.grad.abs().sum() > 0
        else:
            assert leaf.grad is None


def test_texture_feature_feeds_matching_and_reduce_and_decoder_skips_pre_matching_f2():
    target, sources, K, T = small_inputs()
    for fusion, texture_channels in ((True, 128), (False, 64)):
        torch.manual_seed(0)
        net = MultiFrameDepthNet(num_depth_bins=16, fusion=fusion).eval()
        assert net.reduce[0].in_channels == texture_channels + 16
        seen = {}

        def keep(name, seen=seen):
            return lambda module, args, out: seen.update({name: args[0]})

        net.reduce.register_forward_hook(keep("reduce"))
        net.decoder.register_forward_hook(keep("skips"))
        with torch.no_grad():
            net(target, sources, K, T, 0.5, 20.0)
            f1, f2, texture = net.texture_features(target)
        assert texture.shape[1] == texture_channels
        assert torch.equal(seen["reduce"][:, :texture_channels], texture)
        assert torch.equal(seen["skips"][0], f1) and torch.equal(seen["skips"][1], f2)
        assert torch.equal(texture[:, :64], f2)  # F_ms = F_2 + F_12 + F_32


def test_fusion_widths_are_constructor_arguments():
    net = MultiFrameDepthNet(num_depth_bins=8, fusion_channels=(16, 8)).eval()
    assert net.fusion.out_channels == 64 + 16 + 8
    assert net.reduce[0].in_channels == 88 + 8
    target, sources, K, T = small_inputs(B=1)
    with torch.no_grad():
        assert net(target, sources, K, T, 0.5, 20.0)[("disp", 0)].shape == (1, 1, 64, 96)
    assert MultiFrameDepthNet().fusion.out_channels == 128  # the documented 32 / 32
    with pytest.raises(ValueError, match="'matching'"):
        MultiFrameDepthNet(matching="ManyDepth")


def test_manydepth_matching_accepts_a_zero_pose_as_no_lookup_frame():
    """Under ManyDepth's matching an all-zero pose leaves the volume all
    missing, so that sample's output equals the zero-cost-volume one."""
    target, sources, K, T = small_inputs()
    torch.manual_seed(0)
    net = MultiFrameDepthNet(num_depth_bins=16, fusion=False, matching="manydepth").eval()
    T_missing = T.clone()
    T_missing[0] = 0
    with torch.no_grad():
        missing = net(target, sources, K, T_missing, 0.5, 20.0)
        zeroed = net(target, sources, K, T, 0.5, 20.0, zero_cost_volume=torch.tensor([True, False]))
    assert not missing["confidence"][0].any() and missing["confidence"][1].any()
    for s in range(4):
        torch.testing.assert_close(missing[("disp", s)], zeroed[("disp", s)], rtol=0, atol=0)


def test_cpp_and_reference_cost_volume_give_the_same_network_output():
    target, sources, K, T = small_inputs(S=2)
    torch.manual_seed(0)
    net = MultiFrameDepthNet(num_depth_bins=16, cost_volume_backend="cpp").eval()
    with torch.no_grad():
        cpp = net(target, sources, K, T, 0.5, 20.0)
        net.cost_volume_backend = "reference"
        ref = net(target, sources, K, T, 0.5, 20.0)
    assert torch.equal(cpp["confidence"], ref["confidence"])
    for s in range(4):
        torch.testing.assert_close(cpp[("disp", s)], ref[("disp", s)], rtol=1e-4, atol=1e-5)


def test_zero_cost_volume_augmentation_and_per_sample_ranges():
    target, sources, K, T = small_inputs()
    torch.manual_seed(0)
    net = MultiFrameDepthNet(num_depth_bins=16).eval()
    with torch.no_grad():
        plain = net(target, sources, K, T, 0.5, 20.0)
        zeroed = net(target, sources, K, T, 0.5, 20.0, zero_cost_volume=torch.tensor([True, False]))
        ranges = net(target, sources, K, T, torch.tensor([0.5, 1.0]), torch.tensor([20.0, 30.0]))
    # At initialisation the volume reaches the disparity only through layer2 ..
    # layer4 (the 1/4 skip is the pre-matching F_2), so its effect is small.
    assert (zeroed[("disp", 0)][0] - plain[("disp", 0)][0]).abs().max() > 1e-6
    assert torch.equal(zeroed[("disp", 0)][1], plain[("disp", 0)][1])
    assert torch.equal(ranges[("disp", 0)][0], plain[("disp", 0)][0])
    assert (ranges[("disp", 0)][1] - plain[("disp", 0)][1]).abs().max() > 1e-6
    assert ranges["lowest_cost"][1].min() >= 1.0 and plain["lowest_cost"].max() <= 20.0


def test_eval_mode_is_deterministic_and_state_dict_round_trips():
    target, sources, K, T = small_inputs()
    torch.manual_seed(0)
    net = MultiFrameDepthNet(num_depth_bins=16, fusion=False).eval()
    torch.manual_seed(1)
    other = MultiFrameDepthNet(num_depth_bins=16, fusion=False).eval()
    with torch.no_grad():
        first = net(target, sources, K, T, 0.5, 20.0)[("disp", 0)]
        assert torch.equal(first, net(target, sources, K, T, 0.5, 20.0)[("disp", 0)])
        assert not torch.allclose(first, other(target, sources, K, T, 0.5, 20.0)[("disp", 0)])
        other.load_state_dict(net.state_dict())
        assert torch.equal(first, other(target, sources, K, T, 0.5, 20.0)[("disp", 0)])


def test_pose_net_zero_output_is_the_identity_and_order_is_temporal():
    pose = PoseNet().eval()
    torch.nn.init.zeros_(pose.decoder.pose2.weight)
    torch.nn.init.zeros_(pose.decoder.pose2.bias)
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(pose(a, b, -1), torch.eye(4).expand(2, 4, 4))
        assert torch.equal(pose(a, b, 1), torch.eye(4).expand(2, 4, 4))
    torch.manual_seed(0)
    pose = PoseNet().eval()
    with torch.no_grad():
        before = pose(a, b, -1)  # network sees (b, a), output inverted
        axis_angle, translation = pose.pose_vectors(b, a)
    from mfdgeo.geometry import pose_vector_to_matrix

    torch.testing.assert_close(before, pose_vector_to_matrix(axis_angle, translation, invert=True))
    with pytest.raises(ValueError, match="source_offset"):
        pose(a, b, 0)


def test_depth_decoder_channels_follow_monodepth2():
    decoder = DepthDecoder((64, 64, 128, 256, 512))
    widths = [block.conv.conv.out_channels for block in decoder.upconv0]
    assert widths == [256, 128, 64, 32, 16]
    assert decoder.upconv1[0].conv.conv.in_channels == 256 + 256  # skip from the 1/16 feature
    assert decoder.upconv1[-1].conv.conv.in_channels == 16  # no skip at full resolution


def test_teacher_and_pose_parameters_all_get_gradients():
    torch.manual_seed(0)
    image = torch.rand(2, 3, 64, 96)
    teacher = SingleFrameDepthNet("hrnet18")
    teacher(image)[("disp", 0)].mean().backward()
    pose = PoseNet()
    pose(image, image.flip(-1), 1)[:, :3, :].square().sum().backward()
    for net in (teacher, pose):
        for name, param in net.named_parameters():
            assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_cost_volume_bins_linear_inverse_and_a_farther_last_bin():
    from mfdgeo.models.multiframe import cost_volume_bins

    like = torch.zeros(1, dtype=torch.float64)
    linear = cost_volume_bins(1.0, 5.0, 5, 2, like)
    torch.testing.assert_close(linear, torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]] * 2).double())
    # Uniform in 1 / depth from 1 / 4 to 1 / 1, ascending in depth (ManyDepth's inverse bins).
    inverse = cost_volume_bins(1.0, 4.0, 4, 1, like, "inverse")
    torch.testing.assert_close(1 / inverse, torch.tensor([[1.0, 0.75, 0.5, 0.25]]).double())
    per_image = cost_volume_bins(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 6.0]), 3, 2, like)
    torch.testing.assert_close(per_image, torch.tensor([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]).double())
    with pytest.raises(ValueError, match="'mode' must be one of"):
        cost_volume_bins(1.0, 2.0, 3, 1, like, "log")
    # The network's farthest bin is max_bin_scale x max_depth: the lowest-cost
    # depth of a volume can reach beyond the range it is given.
    torch.manual_seed(0)
    target, sources, K, T = small_inputs()
    seen = {}
    for scale in (1.0, 4.0):
        net = MultiFrameDepthNet(num_depth_bins=8, max_bin_scale=scale, binning="inverse").eval()
        with torch.no_grad():
            seen[scale] = net(target, sources, K, T, 0.5, 2.0)["lowest_cost"]
        assert seen[scale].min() >= 0.5 - 1e-6 and seen[scale].max() <= 2.0 * scale + 1e-5
    assert seen[4.0].max() > 2.0 + 1e-3
    with pytest.raises(ValueError, match="'max_bin_scale'"):
        MultiFrameDepthNet(num_depth_bins=8, max_bin_scale=0.5)


def test_the_bins_options_reach_the_network_and_its_checkpoint(tmp_path):
    from helpers import architecture_options

    from mfdgeo.engine.checkpoint import load_networks, save_weights
    from mfdgeo.engine.networks import build_networks

    options = architecture_options(
        num_depth_bins=8, depth_binning="inverse", max_depth_bin_scale=4.0
    )
    nets = build_networks(options)
    assert (nets.depth.binning, nets.depth.max_bin_scale) == ("inverse", 4.0)
    save_weights(tmp_path / "w", nets, options)
    loaded = load_networks(tmp_path / "w")
    assert (loaded.depth.binning, loaded.depth.max_bin_scale) == ("inverse", 4.0)
    # A run from before the option (no such keys) keeps ManyDepth's bins.
    old = {k: v for k, v in options.items() if k not in ("depth_binning", "max_depth_bin_scale")}
    assert (build_networks(old).depth.binning, build_networks(old).depth.max_bin_scale) == (
        "linear",
        1.0,
    )
