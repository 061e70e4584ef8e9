"""Input handling specific to cost_volume: other dtypes through the reference,
the count that the raw backward and postprocess_cost_volume take. The checks
that every op shares (bad shapes, dtypes, devices, layouts, non-finite
matrices, borders, raw-op and fake checks) are in test_op_contracts.py."""

import re

import pytest
import torch
from helpers import cost_volume_case, requires_cpp

import mfdgeo.ops as ops
from mfdgeo.ops._projection import projection_matrices

B, S, C, H, W, D = 2, 2, 3, 6, 8, 4


def good():
    return {
        "target": torch.randn(B, C, H, W),
        "sources": torch.randn(B, S, C, H, W),
        "K": torch.tensor([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]),
        "T": torch.eye(4).expand(B, S, 4, 4),
        "depth_bins": torch.linspace(1, 5, D),
    }


def test_auto_backend_sends_other_dtypes_to_the_reference():
    # The reference matches half-precision features with float32 geometry.
    args = good()
    target, sources = args["target"].bfloat16(), args["sources"].bfloat16()
    K, T, bins = args["K"], args["T"], args["depth_bins"]
    expected = ops.cost_volume(target.float(), sources.float(), K, T, bins, backend="reference")
    cost, count = ops.cost_volume(target, sources, K, T, bins)
    assert cost.dtype == torch.bfloat16
    assert torch.equal(count, expected[1])
    torch.testing.assert_close(cost, expected[0].bfloat16())


# --- the count given to the raw backward --------------------------------------------


def raw_backward_args(rules):
    """Valid arguments of cost_volume_backward, from a case with valid and invalid matches."""
    target, sources, K, T, bins, kwargs = cost_volume_case(S=2, C=3, H=8, W=10, D=4, seed=4)
    projection = projection_matrices("test", K, K[:, None].expand(-1, 2, 3, 3), T)
    bins = bins.expand(target.shape[0], -1).contiguous()
    target = target.permute(0, 2, 3, 1).contiguous()
    sources = sources.permute(0, 1, 3, 4, 2).contiguous()
    manydepth = rules == "manydepth"
    cost, count = torch.ops.mfdgeo.cost_volume_forward(
        target, sources, projection, bins, kwargs["border"], manydepth
    )
    assert 0 < (count > 0).float().mean() < 1 and count.max() == 2
    grad = torch.randn(cost.shape, generator=torch.Generator().manual_seed(2), dtype=cost.dtype)
    return [grad, target, sources, projection, bins, count, kwargs["border"], manydepth]


@requires_cpp
@pytest.mark.parametrize("rules", ["mfdgeo", "manydepth"])
@pytest.mark.parametrize("value", [-1, 3, 2**31 - 1, -(2**31)])
def test_raw_backward_refuses_a_count_outside_0_to_S(rules, value):
    """count is the forward's: in [0, S]. One element outside is refused."""
    args = raw_backward_args(rules)
    count = args[5].clone()
    count[1, 2, 3, 4] = value
    args[5] = count
    with pytest.raises(ValueError, match=re.escape("argument 'count'")):
        torch.ops.mfdgeo.cost_volume_backward(*args)


@requires_cpp
@pytest.mark.parametrize("rules", ["mfdgeo", "manydepth"])
def test_raw_backward_with_zero_count_at_valid_matches_stays_finite(rules):
    """A count of 0 where a view matched (not what the forward returned, but
    in range) gives finite gradients; the kernel divides by max(count, 1), so
    for rules="mfdgeo" it is exactly the gradient of a count of 1 there."""
    args = raw_backward_args(rules)
    count = args[5]
    zeroed = torch.where(count > 0, torch.zeros_like(count), count)
    grads = torch.ops.mfdgeo.cost_volume_backward(*args[:5], zeroed, *args[6:])
    for grad in grads:
        assert torch.isfinite(grad).all()
        assert grad.abs().sum() > 0
    if rules == "mfdgeo":
        ones = torch.where(count > 0, torch.ones_like(count), count)
        expected = torch.ops.mfdgeo.cost_volume_backward(*args[:5], ones, *args[6:])
        for grad, want in zip(grads, expected, strict=True):
            assert torch.equal(grad, want)


# --- postprocess_cost_volume ------------------------------------------------------------


def volume():
    cost = torch.rand(2, 3, 4, 5)
    count = torch.randint(0, 3, (2, 3, 4, 5), dtype=torch.int32)
    return cost, count, torch.tensor([1.0, 2.0, 3.0])


BAD_COUNT = {
    "meta": (lambda c: c.to("meta"), "must be on the device of 'cost' (cpu), got meta"),
    "float": (lambda c: c.float(), "must be an integer tensor, got torch.float32"),
    "bool": (lambda c: c > 0, "must be an integer tensor, got torch.bool"),
    "shape": (lambda c: c[:, :2], "must have shape [2, 3, 4, 5], got [2, 2, 4, 5]"),
    "list": (lambda c: c.tolist(), "must have shape [2, 3, 4, 5]"),
}


@pytest.mark.parametrize("bad", sorted(BAD_COUNT))
def test_postprocess_refuses_a_count_it_cannot_use(bad):
    cost, count, bins = volume()
    make, message = BAD_COUNT[bad]
    expected = re.escape(f"postprocess_cost_volume: argument 'count' {message}")
    with pytest.raises(ValueError, match=expected):
        ops.postprocess_cost_volume(cost, make(count), bins)


def test_postprocess_refuses_bins_on_another_device():
    cost, count, bins = volume()
    with pytest.raises(ValueError, match=re.escape("argument 'depth_bins' must be on the device")):
        ops.postprocess_cost_volume(cost, count, bins.to("meta"))
