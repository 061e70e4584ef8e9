"""Bad input to cost_volume raises ValueError naming the argument, with the
expected and the actual shape; direct calls of the C++ op are guarded too."""

import re

import pytest
import torch
from helpers import BACKENDS

import mfdgeo.ops as ops

B, S, C, H, W, D = 2, 2, 3, 6, 8, 4


def good():
    return {
        "target": torch.randn(B, C, H, W),
        "sources": torch.randn(B, S, C, H, W),
        "K": torch.tensor([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]),
        "T": torch.eye(4).expand(B, S, 4, 4),
        "depth_bins": torch.linspace(1, 5, D),
    }


def call(backend="auto", **changes):
    args = good()
    args.update(changes)
    positional = [args.pop(k) for k in ("target", "sources", "K", "T", "depth_bins")]
    return ops.cost_volume(*positional, backend=backend, **args)


BAD = [
    ({"target": torch.randn(C, H, W)}, "target", "[B, C, H, W]", "[3, 6, 8]"),
    ({"target": torch.randn(B, 0, H, W)}, "target", "C >= 1", "[2, 0, 6, 8]"),
    ({"target": torch.randint(0, 3, (B, C, H, W))}, "target", "floating", "torch.int64"),
    ({"sources": torch.randn(B, S, C + 1, H, W)}, "sources", "[2, S, 3, 6, 8]", "[2, 2, 4, 6, 8]"),
    ({"sources": torch.randn(B + 1, S, C, H, W)}, "sources", "[2, S, 3, 6, 8]", "[3, 2, 3, 6, 8]"),
    ({"sources": torch.randn(B, C, H, W + 1)}, "sources", "[2, S, 3, 6, 8]", "[2, 3, 6, 9]"),
    (
        {"sources": torch.randn(B, 0, C, H, W), "T": torch.eye(4).expand(B, 0, 4, 4)},
        "sources",
        "S >= 1",
        "[2, 0, 3, 6, 8]",
    ),
    (
        {"sources": torch.randn(B, S, C, H, W, dtype=torch.float64)},
        "sources",
        "dtype",
        "torch.float64",
    ),
    ({"K": torch.randn(B, 3, 4)}, "K", "[2, 3, 3] or [2, 4, 4]", "[2, 3, 4]"),
    ({"K": torch.eye(3).expand(B + 1, 3, 3)}, "K", "[2, 3, 3]", "[3, 3, 3]"),
    ({"K": [[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]}, "K", "torch.Tensor", "list"),
    ({"K": torch.zeros(3, 3)}, "K", "singular", ""),
    ({"K_source": torch.eye(3).expand(B, S + 1, 3, 3)}, "K_source", "[2, 2, 3, 3]", "[2, 3, 3, 3]"),
    ({"K_source": torch.eye(2)}, "K_source", "[2, 3, 3]", "[2, 2]"),
    ({"T": torch.eye(4)[:3].expand(B, S, 3, 4)}, "T", "[2, 2, 4, 4]", "[2, 2, 3, 4]"),
    ({"T": torch.eye(4).expand(B, 4, 4)}, "T", "[2, 2, 4, 4]", "[2, 4, 4]"),
    ({"T": torch.eye(4).expand(B + 1, S, 4, 4)}, "T", "[2, 2, 4, 4]", "[3, 2, 4, 4]"),
    ({"depth_bins": torch.rand(B + 1, D) + 1}, "depth_bins", "[D] or [2, D]", "[3, 4]"),
    ({"depth_bins": torch.empty(0)}, "depth_bins", "D >= 1", "[0]"),
    ({"depth_bins": torch.tensor([1.0, 0.0, 2.0])}, "depth_bins", "positive", "0.0"),
    ({"depth_bins": torch.tensor([1.0, -2.0])}, "depth_bins", "positive", "-2.0"),
    ({"depth_bins": torch.tensor([1.0, float("nan")])}, "depth_bins", "positive", "nan"),
    ({"border": -1}, "border", "int in [0, 2147483647]", "-1"),
    ({"border": 1.5}, "border", "int >= 0", "1.5"),
    ({"border": 2**63}, "border", "int in [0, 2147483647]", str(2**63)),
    ({"backend": "cuda"}, "backend", "one of", "'cuda'"),
]


@pytest.mark.parametrize(
    "changes,name,expected,got", BAD, ids=[f"{b[1]}-{i}" for i, b in enumerate(BAD)]
)
def test_bad_input_raises_value_error_naming_the_argument(changes, name, expected, got):
    with pytest.raises(ValueError) as info:
        call(**changes)
    message = str(info.value)
    assert f"'{name}'" in message
    assert expected in message
    assert got in message


@pytest.mark.parametrize("backend", BACKENDS)
def test_both_backends_check_the_same_way(backend):
    with pytest.raises(ValueError, match=re.escape("'sources'")):
        call(backend=backend, sources=torch.randn(B, S, C + 1, H, W))
    with pytest.raises(ValueError, match=re.escape("'depth_bins'")):
        call(backend=backend, depth_bins=torch.tensor([-1.0]))


def test_cpp_backend_rejects_dtypes_it_does_not_run():
    with pytest.raises(ValueError, match="backend='cpp'.*float16"):
        call(
            backend="cpp",
            target=torch.randn(B, C, H, W).half(),
            sources=torch.randn(B, S, C, H, W).half(),
        )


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


def raw_args():
    # The op itself takes channels-last features.
    target = torch.randn(B, H, W, C)
    sources = torch.randn(B, S, H, W, C)
    projection = torch.eye(4, dtype=torch.float64).expand(B, S, 4, 4).contiguous()
    bins = torch.linspace(1, 5, D, dtype=torch.float64).expand(B, D).contiguous()
    return [target, sources, projection, bins, 2]


RAW_BAD = [
    (1, torch.randn(B, S, H + 1, W, C), "sources"),
    (1, torch.randn(B, S, H, W), "sources"),
    (2, torch.eye(4, dtype=torch.float64).expand(B, S + 1, 4, 4), "projection"),
    (2, torch.eye(4).expand(B, S, 4, 4), "projection"),
    (3, torch.ones(B + 1, D, dtype=torch.float64), "depth_bins"),
    (3, torch.ones(B, D), "depth_bins"),
    (0, torch.randn(B, H, W, C, dtype=torch.float64), "sources"),
    (4, -1, "border"),
]


@pytest.mark.requires_cpp
@pytest.mark.parametrize("index,value,name", RAW_BAD)
def test_direct_op_calls_are_checked_in_cpp(index, value, name):
    args = raw_args()
    args[index] = value
    with pytest.raises(ValueError, match=re.escape(f"'{name}'")):
        torch.ops.mfdgeo.cost_volume_forward(*args)


@pytest.mark.requires_cpp
def test_direct_backward_call_checks_grad_and_count():
    target, sources, projection, bins, border = raw_args()
    cost, count = torch.ops.mfdgeo.cost_volume_forward(target, sources, projection, bins, border)
    with pytest.raises(ValueError, match="'grad_cost'"):
        torch.ops.mfdgeo.cost_volume_backward(
            cost[:, :-1], target, sources, projection, bins, count, border
        )
    with pytest.raises(ValueError, match="'count'"):
        torch.ops.mfdgeo.cost_volume_backward(
            cost, target, sources, projection, bins, count.float(), border
        )
