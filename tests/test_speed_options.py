"""The trainer's speed options change nothing beyond float noise, except
bfloat16, which stays within its documented precision: one step of the
final recipe with each option against the plain float32 step, on the same
weights and the same synthetic batch (benchmarks.step_inputs, which
benchmarks/train_step.py times)."""

import pytest
import torch

from benchmarks.step_inputs import synthetic_batch, trainer_options
from mfdgeo.engine.trainer import Trainer

pytestmark = pytest.mark.requires_cpp


def make(*extra, recipe="final", size=64):
    opt = trainer_options(recipe, size, size, 2, 8, ["--adam", "loop", *extra])
    opt.threads = None
    return Trainer(opt, load_data=False)


def forward(trainer, batch):
    result = trainer.compute_loss(batch)
    return result.loss, result.outputs


def flat_grads(trainer):
    return torch.cat([p.grad.reshape(-1) for p in trainer.params if p.grad is not None])


@pytest.fixture(scope="module")
def plain():
    trainer = make()
    batch = synthetic_batch(trainer.opt)
    loss, out = forward(trainer, batch)
    trainer.backward(loss)
    return trainer, batch, loss.detach(), out, flat_grads(trainer)


@pytest.mark.slow
def test_channels_last_is_float_noise(plain):
    _, batch, loss, out, grads = plain
    trainer = make("--channels_last")
    last = torch.channels_last
    assert any(
        p.dim() == 4 and p.is_contiguous(memory_format=last) and not p.is_contiguous()
        for p in trainer.nets.teacher.parameters()
    )
    other_loss, other = forward(trainer, batch)
    torch.testing.assert_close(other_loss.detach(), loss, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(other.depths[0], out.depths[0], rtol=1e-4, atol=1e-5)
    trainer.backward(other_loss)
    # Another convolution algorithm sums in another order: float32 noise,
    # amplified by BatchNorm in HRNet's coarsest branch (2 x 2 pixels at this
    # size: measured 5e-4 of the gradient's norm, the loss equal to 1e-7). A
    # layout bug moves the gradient by its own size.
    error = (flat_grads(trainer) - grads).norm() / grads.norm()
    assert error < 2e-3


def network_grads(trainer) -> dict:
    return {
        name: torch.cat([p.grad.reshape(-1) for p in net.parameters() if p.grad is not None])
        for name, net in trainer.nets.modules().items()
    }


def perturbed(batch, relative: float, seed: int = 5) -> dict:
    """The batch with every image scaled by 1 + relative * N(0, 1) per pixel."""
    g = torch.Generator().manual_seed(seed)
    return {
        k: v * (1 + relative * torch.randn(v.shape, generator=g))
        if isinstance(k, tuple) and k[0] in ("color", "color_aug")
        else v
        for k, v in batch.items()
    }


@pytest.mark.slow
def test_bfloat16_is_within_the_noise_of_one_bfloat16_rounding_of_the_inputs():
    """bfloat16 keeps 8 bits of mantissa (0.4 % per rounding). Its step must
    stay as close to the float32 step as the float32 step is to itself on
    images perturbed by 0.4 %: the networks at initialisation amplify any
    such noise (HRNet's gradient moves to a cosine of about 0.65 either way,
    the multi-frame network's stays above 0.99 either way)."""
    runs = {}
    for name, extra, noise in (
        ("float32", [], 0.0),
        ("perturbed", [], 0.004),
        ("bfloat16", ["--precision", "bfloat16", "--channels_last"], 0.0),
    ):
        trainer = make(*extra, size=128)
        batch = synthetic_batch(trainer.opt)
        loss, out = forward(trainer, perturbed(batch, noise) if noise else batch)
        trainer.backward(loss)
        runs[name] = (float(loss.detach()), out, network_grads(trainer))
    loss, out, grads = runs["float32"]
    other_loss, other, other_grads = runs["bfloat16"]
    # Depths, poses and the cost volume's outputs leave the networks in float32.
    for tensor in (
        other.depths[0],
        other.teacher_depths[0],
        other.lowest_cost,
        *other.poses.values(),
    ):
        assert tensor.dtype == torch.float32
    assert abs(other_loss - loss) < 0.01 * loss
    for mine, theirs in (
        (other.depths[0], out.depths[0]),
        (other.teacher_depths[0], out.teacher_depths[0]),
    ):
        assert ((mine - theirs).abs() / theirs).median() < 0.01
        assert not torch.equal(mine, theirs)  # it did run in bfloat16
    for f, T in other.poses.items():
        torch.testing.assert_close(T, out.poses[f], rtol=0, atol=2e-3)
    noisy_grads = runs["perturbed"][2]
    cos = torch.nn.functional.cosine_similarity
    for name in grads:
        bf16 = cos(other_grads[name], grads[name], dim=0)
        noise = cos(noisy_grads[name], grads[name], dim=0)
        assert bf16 > noise - 0.05, name
    assert cos(other_grads["depth"], grads["depth"], dim=0) > 0.99


@pytest.mark.slow
def test_fused_and_foreach_adam_are_the_loop_up_to_rounding(plain):
    """Two of Adam's updates with the step's gradients (the same ones each
    time, so that the networks' amplification of rounding does not enter)."""
    before, *_ = plain
    grads = [None if p.grad is None else p.grad.clone() for p in before.params]
    updated = {}
    for adam in ("loop", "fused", "foreach"):
        trainer = make("--adam", adam)
        assert bool(trainer.optimizer.defaults["fused"]) == (adam == "fused")
        for _ in range(2):  # the second update uses Adam's moments
            for p, g in zip(trainer.params, grads, strict=True):
                p.grad = None if g is None else g.clone()
            trainer.optimizer.step()
        updated[adam] = torch.cat([p.detach().reshape(-1) for p in trainer.params])
    start = torch.cat([p.detach().reshape(-1) for p in before.params])
    assert (updated["loop"] - start).abs().max() > 1e-4  # two steps of lr 1e-4 moved it
    for adam in ("fused", "foreach"):
        torch.testing.assert_close(updated[adam], updated["loop"], rtol=1e-6, atol=1e-9)


def test_float64_networks_stay_float64():
    """The float32 heads and cost-volume casts are "at least float32": a
    float64 network (e.g. for gradcheck) computes in float64 throughout."""
    from mfdgeo.models import MultiFrameDepthNet, PoseNet, SingleFrameDepthNet

    torch.manual_seed(0)
    x = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    K = torch.tensor([[[40.0, 0, 32], [0, 40, 32], [0, 0, 1]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None, None].clone()
    T[..., 2, 3] = 0.5
    depth = MultiFrameDepthNet(num_depth_bins=4).double()(x, x[:, None], K, T, 1.0, 10.0)
    assert depth[("disp", 0)].dtype == depth["lowest_cost"].dtype == torch.float64
    assert PoseNet().double()(x, x, -1).dtype == torch.float64
    teacher = SingleFrameDepthNet("resnet18", scales=(0,)).double()
    assert teacher(x)[("disp", 0)].dtype == torch.float64


@pytest.mark.parametrize("extra", [(), ("--use_future_frame",)])
def test_reusing_the_loss_poses_is_the_second_pose_pass(extra):
    """The cost volume's pose of frame -1 (and +1) is the loss pass's, and its
    BatchNorm update is replayed: the same step as ManyDepth's second pass."""
    runs = {}
    for reuse in (False, True):
        trainer = make(*extra, recipe="manydepth")
        trainer.training_step.reuse_loss_poses = reuse
        assert trainer.nets.pose.training
        passes = []
        trainer.nets.pose.register_forward_hook(lambda *args, seen=passes: seen.append(1))
        batch = synthetic_batch(trainer.opt)
        loss, out = forward(trainer, batch)
        trainer.backward(loss)
        runs[reuse] = trainer, loss.detach(), flat_grads(trainer), len(passes)
    (plain, plain_loss, plain_grads, plain_passes), (fast, loss, grads, passes) = runs.values()
    assert (
        plain_passes == passes + len(fast.config.matching_ids) == 2 + len(fast.config.matching_ids)
    )
    assert torch.equal(loss, plain_loss) and torch.equal(grads, plain_grads)
    buffers = dict(plain.nets.pose.named_buffers())
    moved = 0
    for name, value in fast.nets.pose.named_buffers():
        if name.endswith("num_batches_tracked"):
            assert value == buffers[name] == 3 + len(fast.config.matching_ids) - 1
        else:
            torch.testing.assert_close(value, buffers[name], rtol=1e-6, atol=1e-7)
            moved += int(not torch.equal(value, torch.zeros_like(value)))
    assert moved > 0
