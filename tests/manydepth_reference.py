"""Plain-torch transcriptions of ManyDepth's networks, written for the tests
from reading ManyDepth's behaviour (not its code): its plane sweep
(ResnetEncoderMatching.match_features and the post-processing of its
forward), and functional forwards of its ResNet-18 encoders and Monodepth2's
depth and pose decoders that read ManyDepth-named state dicts directly, so
that a key-mapping mistake in mfdgeo.models.load_manydepth cannot cancel out."""

import torch
import torch.nn.functional as F


def manydepth_matching(current, lookups, poses, K, bins):
    """ManyDepth's plane sweep, one batch item at a time as it runs.

    current [B, C, h, w]; lookups [B, S, C, h, w]; poses [B, S, 4, 4]
    (target -> lookup camera); K [B, 3, 3] at the matching resolution; bins
    [D]. Returns (cost [B, D, h, w] after missing bins are set to the pixel's
    maximum, raw cost, counts, confidence [B, h, w] bool, lowest-cost bin index
    [B, h, w])."""
    B, S, C, h, w = lookups.shape
    D = bins.shape[0]
    dtype = current.dtype
    K4 = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    K4[:, :3, :3] = K
    inv_K4 = torch.linalg.inv(K4)
    v, u = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    pixels = torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=dtype)])  # [3, hw]
    filled_all, raw_all, count_all, confidence_all, argmin_all = [], [], [], [], []
    for b in range(B):
        cost = torch.zeros(D, h, w, dtype=dtype)
        counts = torch.zeros(D, h, w, dtype=dtype)
        # BackprojectDepth: depth * K^-1 [u, v, 1], made homogeneous, one per bin.
        rays = inv_K4[b, :3, :3] @ pixels
        world = torch.cat([bins[:, None, None] * rays, torch.ones(D, 1, h * w, dtype=dtype)], 1)
        for s in range(S):
            pose = poses[b, s]
            if pose.sum() == 0:  # a missing lookup frame
                continue
            # Project3D: P = (K T)[:3], normalised grid coordinates.
            P = (K4[b] @ pose)[:3]
            cam = P @ world  # [D, 3, hw]
            pix = cam[:, :2] / (cam[:, 2:3] + 1e-7)
            pix = pix.reshape(D, 2, h, w).permute(0, 2, 3, 1).clone()
            pix[..., 0] /= w - 1
            pix[..., 1] /= h - 1
            grid = (pix - 0.5) * 2
            lookup = lookups[b, s][None].repeat(D, 1, 1, 1)
            warped = F.grid_sample(
                lookup, grid, mode="bilinear", padding_mode="zeros", align_corners=True
            )
            x = (grid[..., 0] / 2 + 0.5) * (w - 1)
            y = (grid[..., 1] / 2 + 0.5) * (h - 1)
            edge = ((x >= 2) & (x <= w - 2) & (y >= 2) & (y <= h - 2)).to(dtype)
            current_mask = torch.zeros_like(edge)
            current_mask[:, 2:-2, 2:-2] = 1
            edge = edge * current_mask
            diffs = (warped - current[b : b + 1]).abs().mean(1) * edge
            cost = cost + diffs
            counts = counts + (diffs > 0).to(dtype)
        cost = cost / (counts + 1e-7)
        missing = (cost == 0).to(dtype)
        filled = cost * (1 - missing) + cost.max(0)[0][None] * missing
        confidence = ((filled * (1 - missing)) > 0).sum(0) == D
        viz = filled.clone()
        viz[viz == 0] = 100
        argmin_all.append(viz.min(0)[1])
        filled_all.append(filled)
        raw_all.append(cost)
        count_all.append(counts)
        confidence_all.append(confidence)
    stack = torch.stack
    return (
        stack(filled_all),
        stack(raw_all),
        stack(count_all),
        stack(confidence_all),
        stack(argmin_all),
    )


BN_EPS = 1e-5  # torch's BatchNorm2d default, which torchvision's ResNet keeps


def batch_norm(x, state, prefix):
    return F.batch_norm(
        x,
        state[prefix + "running_mean"],
        state[prefix + "running_var"],
        state[prefix + "weight"],
        state[prefix + "bias"],
        training=False,
        eps=BN_EPS,
    )


def basic_block(x, state, prefix, stride):
    out = F.conv2d(x, state[prefix + "conv1.weight"], stride=stride, padding=1)
    out = F.relu(batch_norm(out, state, prefix + "bn1."))
    out = batch_norm(
        F.conv2d(out, state[prefix + "conv2.weight"], padding=1), state, prefix + "bn2."
    )
    identity = x
    if prefix + "downsample.0.weight" in state:
        identity = F.conv2d(x, state[prefix + "downsample.0.weight"], stride=stride)
        identity = batch_norm(identity, state, prefix + "downsample.1.")
    return F.relu(out + identity)


def resnet_layer(x, state, prefix, stride):
    """Two basic blocks, the first with ``stride`` (ResNet-18's layers)."""
    return basic_block(basic_block(x, state, prefix + "0.", stride), state, prefix + "1.", 1)


def stem(images, state, conv, bn):
    """Monodepth2's input normalisation, then conv1, bn1, relu."""
    x = F.conv2d((images - 0.45) / 0.225, state[conv], stride=2, padding=3)
    return F.relu(batch_norm(x, state, bn))


def resnet_encoder(images, state):
    """Monodepth2's ResnetEncoder (keys ``encoder.*``): five features."""
    f0 = stem(images, state, "encoder.conv1.weight", "encoder.bn1.")
    features = [f0, resnet_layer(F.max_pool2d(f0, 3, 2, 1), state, "encoder.layer1.", 1)]
    for layer in (2, 3, 4):
        features.append(resnet_layer(features[-1], state, f"encoder.layer{layer}.", 2))
    return features


def reflect_conv3x3(x, state, prefix):
    return F.conv2d(
        F.pad(x, (1, 1, 1, 1), mode="reflect"), state[prefix + "weight"], state[prefix + "bias"]
    )


def depth_decoder(features, state, scales=(0, 1, 2, 3)):
    """Monodepth2's DepthDecoder from its ModuleList keys: ``decoder.{2k}`` and
    ``decoder.{2k+1}`` are the two ConvBlocks of level i = 4 - k, then
    ``decoder.{10+j}`` the disparity conv of ``scales[j]``. -> {s: disp}."""
    x, out = features[-1], {}
    for i in range(4, -1, -1):
        k = 2 * (4 - i)
        x = F.elu(reflect_conv3x3(x, state, f"decoder.{k}.conv.conv."))
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        if i > 0:
            x = torch.cat([x, features[i - 1]], 1)
        x = F.elu(reflect_conv3x3(x, state, f"decoder.{k + 1}.conv.conv."))
        if i in scales:
            out[i] = torch.sigmoid(
                reflect_conv3x3(x, state, f"decoder.{10 + scales.index(i)}.conv.")
            )
    return out


def matching_depth_net(encoder, decoder, current, lookups, poses, K, min_bin, max_bin):
    """ResnetEncoderMatching + DepthDecoder, as ManyDepth's evaluation runs
    them: current [B, 3, H, W], lookups [B, S, 3, H, W], poses [B, S, 4, 4],
    K [B, 3, 3] at full resolution (ManyDepth passes the 1/4 one; it is the
    same when W and H divide by 4). -> ({s: disp}, lowest-cost disparity
    [B, h, w], confidence [B, h, w] bool)."""
    B, S = lookups.shape[:2]
    D = encoder["reduce_conv.0.weight"].shape[1] - 64

    def features(images):
        f0 = stem(images, encoder, "layer0.0.weight", "layer0.1.")
        return f0, resnet_layer(F.max_pool2d(f0, 3, 2, 1), encoder, "layer1.1.", 1)

    f0, f1 = features(current)
    lookup_feats = features(lookups.flatten(0, 1))[1]
    lookup_feats = lookup_feats.reshape(B, S, *lookup_feats.shape[1:])
    bins = torch.linspace(min_bin, max_bin, D, dtype=torch.float64).to(current.dtype)
    K_quarter = K.clone()
    K_quarter[:, :2] /= 4
    filled, _, _, confidence, argmin = manydepth_matching(f1, lookup_feats, poses, K_quarter, bins)
    volume = filled * confidence[:, None].to(filled.dtype)
    x = F.conv2d(
        torch.cat([f1, volume], 1),
        encoder["reduce_conv.0.weight"],
        encoder["reduce_conv.0.bias"],
        padding=1,
    )
    f2 = resnet_layer(F.relu(x), encoder, "layer2.", 2)
    f3 = resnet_layer(f2, encoder, "layer3.", 2)
    f4 = resnet_layer(f3, encoder, "layer4.", 2)
    return depth_decoder([f0, f1, f2, f3, f4], decoder), 1 / bins[argmin], confidence


def rotation_from_axis_angle(vec):
    """[B, 1, 3] axis-angle -> [B, 4, 4] rotation (Rodrigues, with ManyDepth's
    1e-7 in the axis normalisation)."""
    angle = vec.norm(dim=2, keepdim=True)
    axis = vec / (angle + 1e-7)
    c, s = torch.cos(angle)[:, 0, 0], torch.sin(angle)[:, 0, 0]
    x, y, z = axis[:, 0, 0], axis[:, 0, 1], axis[:, 0, 2]
    one_c = 1 - c
    R = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype)
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = (
        x * x * one_c + c,
        x * y * one_c - z * s,
        x * z * one_c + y * s,
    )
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = (
        y * x * one_c + z * s,
        y * y * one_c + c,
        y * z * one_c - x * s,
    )
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = (
        z * x * one_c - y * s,
        z * y * one_c + x * s,
        z * z * one_c + c,
    )
    R[:, 3, 3] = 1
    return R


def transformation_from_parameters(axis_angle, translation, invert):
    """ManyDepth's pose: T = [t] R, or (R^T)[-t] when inverted. [B, 1, 3] each."""
    R = rotation_from_axis_angle(axis_angle)
    t = -translation if invert else translation
    if invert:
        R = R.transpose(1, 2)
    T = torch.eye(4, dtype=axis_angle.dtype).repeat(axis_angle.shape[0], 1, 1)
    T[:, :3, 3] = t[:, 0]
    return R @ T if invert else T @ R


def pose_net(encoder, decoder, first, second):
    """Pose encoder on (first, second) stacked, pose decoder (``net.0`` ..
    ``net.3``); returns axis-angle and translation of the first frame,
    [B, 1, 3] each."""
    feature = resnet_encoder(torch.cat([first, second], 1), encoder)[-1]
    out = F.relu(F.conv2d(feature, decoder["net.0.weight"], decoder["net.0.bias"]))
    out = F.relu(F.conv2d(out, decoder["net.1.weight"], decoder["net.1.bias"], padding=1))
    out = F.relu(F.conv2d(out, decoder["net.2.weight"], decoder["net.2.bias"], padding=1))
    out = F.conv2d(out, decoder["net.3.weight"], decoder["net.3.bias"]).mean(3).mean(2)
    out = 0.01 * out.reshape(out.shape[0], -1, 1, 6)
    return out[:, 0, :, :3], out[:, 0, :, 3:]
