"""The contracts every op keeps, checked by one harness over a table of ops.

Each entry of ``OPS`` (an ``OpSpec``) describes one op: a builder of seeded
random valid inputs (float64 unless asked otherwise) with the named variants
of each check, the builders of its raw ``torch.ops.mfdgeo.<op>_forward`` /
``_backward`` arguments, which inputs are differentiable, and its tables of
bad input for the public op and for the raw ops. The public call is the same
for every op, ``ops.<op>(**inputs, **options, backend=...)``. Every check is
parametrised over op x variant x backend (``cpp`` needs the extension and is
skipped, with the reason, without it; ``reference`` always runs):

- registration: ``opcheck`` of the raw forward (with and without
  requires_grad) and backward; ``torch.compile(fullgraph=True)`` equals eager,
  gradients included (cpp: aot_eager and inductor; reference: dynamo only);
- gradients: ``gradcheck`` (one thread); second order: a clear
  NotImplementedError from the C++ kernels after a working create_graph=True
  first order, a passing ``gradgradcheck`` from the reference;
- threads (the kernels' parallel loops): the backward is bitwise
  deterministic with 2 threads, and 1 and 2 threads agree;
- precision: float32 against the float64 reference;
- input checks: bad arguments of the public op raise ValueError naming the
  argument, the expected and the actual shape, in both backends; bad
  arguments of the raw ops raise ValueError naming the argument on CPU (the
  kernels' checks) and on meta (the fakes' checks); a single meta argument
  among CPU ones is refused; meta inputs give meta outputs; sparse and mkldnn
  tensors are refused; non-finite K, K_source, T are refused naming the batch
  index;
- backend parity: zero-size inputs get the same answer (result or
  ValueError) from both backends; other dtypes go to the reference.

Properties specific to one op (comparisons with the reference on many shapes,
identities, Monodepth2 / ManyDepth transcriptions, non-finite depth, the
cost volume's count) are in the op's own file.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import pytest
import torch
from helpers import (
    assert_close_to_scale,
    cost_volume_case,
    images,
    intrinsics,
    requires_cpp,
    warp_case,
)

import mfdgeo.ops as ops
from mfdgeo.ops._projection import projection_matrices

BACKEND_NAMES = ("cpp", "reference")


def backend_marks(backend):
    return [requires_cpp] if backend == "cpp" else []


# --- cases --------------------------------------------------------------------


@dataclass
class Case:
    """One call of an op: its tensor (and other) arguments by name, in the
    order of the signature, and its other keyword options."""

    inputs: dict
    options: dict = field(default_factory=dict)

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> Case:
        inputs = {k: fn(v) if isinstance(v, torch.Tensor) else v for k, v in self.inputs.items()}
        return replace(self, inputs=inputs)

    def with_inputs(self, **changes) -> Case:
        return replace(self, inputs={**self.inputs, **changes})


def call(op: str, case: Case, backend: str) -> tuple:
    """The public op; always a tuple of outputs."""
    out = getattr(ops, op)(**case.inputs, **case.options, backend=backend)
    return out if isinstance(out, tuple) else (out,)


def seeded_randn(shape, dtype, seed=1):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def weighted_loss(outputs):
    """A scalar with a seeded random weight on every floating output."""
    loss = 0
    for i, out in enumerate(outputs):
        if out.is_floating_point():
            loss = loss + (out * seeded_randn(out.shape, out.dtype, seed=10 + i)).sum()
    return loss


def leaves(case: Case, names) -> tuple[Case, list[torch.Tensor]]:
    """A copy of ``case`` whose inputs ``names`` are fresh leaves requiring grad."""
    tensors = [case.inputs[n].detach().clone().requires_grad_() for n in names]
    return case.with_inputs(**dict(zip(names, tensors, strict=True))), tensors


def forward_and_gradients(spec: OpSpec, case: Case, backend: str, **grad_kwargs):
    names = spec.differentiable_in(case)
    case, xs = leaves(case, names)
    outputs = call(spec.name, case, backend)
    grads = torch.autograd.grad(weighted_loss(outputs), xs, **grad_kwargs)
    return outputs, grads


# --- the table of ops -----------------------------------------------------------


@dataclass(frozen=True)
class RawBad:
    """A bad raw-op call: ``edit`` changes the valid argument list in place;
    the ValueError must name ``name``."""

    kind: str  # "forward" or "backward"
    id: str
    edit: Callable[[list], None]
    name: str


def put(index, make):
    """An edit that replaces argument ``index`` by ``make(old)`` (or by ``make``)."""

    def edit(args):
        args[index] = make(args[index]) if callable(make) else make

    return edit


def put_all(indices, make):
    def edit(args):
        for index in indices:
            args[index] = make(args[index])

    return edit


def grow(dim):
    """The tensor with one more slice along ``dim``."""
    return lambda t: torch.cat([t, t.narrow(dim, 0, 1)], dim)


@dataclass(frozen=True)
class OpSpec:
    name: str
    build: Callable[..., Case]  # (dtype=torch.float64, **variant) -> Case
    differentiable: tuple[str, ...]  # inputs with gradients (those present in a case)
    raw_forward: Callable[[Case], list]  # the raw forward's arguments
    raw_backward: Callable[[Case], list]  # the raw backward's arguments (runs the forward)
    raw_forward_tensors: tuple[str, ...]  # names of the raw forward's tensor arguments
    raw_backward_tensors: tuple[str, ...]
    raw_grad_args: tuple[int, ...]  # raw forward arguments that take gradients
    variants: dict  # check -> {variant id: build kwargs}
    gradcheck: dict  # gradcheck tolerances
    float32: tuple[float, float]  # rtol, atol of float32 against the float64 reference
    compile_loss: Callable  # outputs -> (scalar, *tensors compared with eager)
    bad_base: Callable[[], Case]  # the valid call that the BAD changes edit
    bad: list  # (changes, argument named, expected text, actual text)
    raw_bad: list  # RawBad
    matrices: tuple[str, ...] = ()  # K-like inputs that must be finite

    def differentiable_in(self, case: Case) -> list[str]:
        return [n for n in self.differentiable if n in case.inputs]


# cost_volume ----------------------------------------------------------------


def cost_volume_build(dtype=torch.float64, rules="mfdgeo", **kwargs):
    target, sources, K, T, bins, extra = cost_volume_case(dtype=dtype, **kwargs)
    inputs = {"target": target, "sources": sources, "K": K, "T": T, "depth_bins": bins}
    if "K_source" in extra:
        inputs["K_source"] = extra["K_source"]
    return Case(inputs, {"border": extra["border"], "rules": rules})


def cost_volume_raw(case):
    i = {k: v.detach() for k, v in case.inputs.items()}
    B, S = i["sources"].shape[:2]
    K_source = i.get("K_source", i["K"][:, None].expand(B, S, 3, 3))
    return [
        i["target"].permute(0, 2, 3, 1).contiguous(),
        i["sources"].permute(0, 1, 3, 4, 2).contiguous(),
        projection_matrices("test", i["K"], K_source, i["T"]),
        i["depth_bins"].expand(B, -1).to(torch.float64).contiguous(),
        case.options["border"],
        case.options["rules"] == "manydepth",
    ]


def cost_volume_raw_backward(case):
    args = cost_volume_raw(case)
    cost, count = torch.ops.mfdgeo.cost_volume_forward(*args)
    return [seeded_randn(cost.shape, cost.dtype), *args[:4], count, *args[4:]]


def cost_volume_compile_loss(outputs, case):
    cost, count = outputs
    filled, confidence, depth = ops.postprocess_cost_volume(
        cost, count, case.inputs["depth_bins"], rules=case.options["rules"]
    )
    return (filled * confidence).sum() + depth.sum(), cost, count


B_, S_, C_, H_, W_, D_ = 2, 2, 3, 6, 8, 4  # the shapes of cost_volume_bad_base


def cost_volume_bad_base():
    """float32, so that a float64 argument is a dtype mismatch."""
    inputs = {
        "target": torch.randn(B_, C_, H_, W_),
        "sources": torch.randn(B_, S_, C_, H_, W_),
        "K": torch.tensor([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]),
        "T": torch.eye(4).expand(B_, S_, 4, 4),
        "depth_bins": torch.linspace(1, 5, D_),
    }
    return Case(inputs)


COST_VOLUME_BAD = [
    ({"target": torch.randn(C_, H_, W_)}, "target", "[B, C, H, W]", "[3, 6, 8]"),
    ({"target": torch.randn(B_, 0, H_, W_)}, "target", "C >= 1", "[2, 0, 6, 8]"),
    ({"target": torch.randint(0, 3, (B_, C_, H_, W_))}, "target", "floating", "torch.int64"),
    (
        {"sources": torch.randn(B_, S_, C_ + 1, H_, W_)},
        "sources",
        "[2, S, 3, 6, 8]",
        "[2, 2, 4, 6, 8]",
    ),
    (
        {"sources": torch.randn(B_ + 1, S_, C_, H_, W_)},
        "sources",
        "[2, S, 3, 6, 8]",
        "[3, 2, 3, 6, 8]",
    ),
    ({"sources": torch.randn(B_, C_, H_, W_ + 1)}, "sources", "[2, S, 3, 6, 8]", "[2, 3, 6, 9]"),
    (
        {"sources": torch.randn(B_, 0, C_, H_, W_), "T": torch.eye(4).expand(B_, 0, 4, 4)},
        "sources",
        "S >= 1",
        "[2, 0, 3, 6, 8]",
    ),
    (
        {"sources": torch.randn(B_, S_, C_, H_, W_, dtype=torch.float64)},
        "sources",
        "dtype",
        "torch.float64",
    ),
    ({"K": torch.randn(B_, 3, 4)}, "K", "[2, 3, 3] or [2, 4, 4]", "[2, 3, 4]"),
    ({"K": torch.eye(3).expand(B_ + 1, 3, 3)}, "K", "[2, 3, 3]", "[3, 3, 3]"),
    ({"K": [[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]}, "K", "torch.Tensor", "list"),
    # Singular with focal lengths that pass the focal-length check (a zero K fails that first).
    ({"K": torch.tensor([[5.0, 5, 4], [5, 5, 3], [0, 0, 1]])}, "K", "singular", ""),
    (
        {"K_source": torch.eye(3).expand(B_, S_ + 1, 3, 3)},
        "K_source",
        "[2, 2, 3, 3]",
        "[2, 3, 3, 3]",
    ),
    ({"K_source": torch.eye(2)}, "K_source", "[2, 3, 3]", "[2, 2]"),
    ({"T": torch.eye(4)[:3].expand(B_, S_, 3, 4)}, "T", "[2, 2, 4, 4]", "[2, 2, 3, 4]"),
    ({"T": torch.eye(4).expand(B_, 4, 4)}, "T", "[2, 2, 4, 4]", "[2, 4, 4]"),
    ({"T": torch.eye(4).expand(B_ + 1, S_, 4, 4)}, "T", "[2, 2, 4, 4]", "[3, 2, 4, 4]"),
    ({"depth_bins": torch.rand(B_ + 1, D_) + 1}, "depth_bins", "[D] or [2, D]", "[3, 4]"),
    ({"depth_bins": torch.empty(0)}, "depth_bins", "D >= 1", "[0]"),
    ({"depth_bins": torch.tensor([1.0, 0.0, 2.0])}, "depth_bins", "positive", "0.0"),
    ({"depth_bins": torch.tensor([1.0, -2.0])}, "depth_bins", "positive", "-2.0"),
    ({"depth_bins": torch.tensor([1.0, float("nan")])}, "depth_bins", "positive", "nan"),
    ({"depth_bins": torch.tensor([1.0, float("inf")])}, "depth_bins", "positive", "inf"),
    ({"border": -1}, "border", "int in [0, 2147483647]", "-1"),
    ({"border": 1.5}, "border", "int >= 0", "1.5"),
    ({"border": True}, "border", "int >= 0", "True"),
    ({"border": 2**31}, "border", "int in [0, 2147483647]", str(2**31)),
    ({"border": 2**63}, "border", "int in [0, 2147483647]", str(2**63)),
    ({"border": -(2**63) - 1}, "border", "int in [0, 2147483647]", str(-(2**63) - 1)),
    ({"rules": "ManyDepth"}, "rules", "one of", "'ManyDepth'"),
    ({"backend": "cuda"}, "backend", "one of", "'cuda'"),
]

COST_VOLUME_RAW_BAD = [
    RawBad("forward", "target-rank3", put(0, lambda t: t[0]), "target"),
    RawBad("forward", "target-dtype", put(0, lambda t: t.float()), "sources"),
    RawBad("forward", "sources-H+1", put(1, grow(2)), "sources"),
    RawBad("forward", "sources-rank4", put(1, lambda s: s[:, 0]), "sources"),
    RawBad("forward", "sources-dtype", put(1, lambda s: s.float()), "sources"),
    RawBad("forward", "projection-S+1", put(2, grow(1)), "projection"),
    RawBad("forward", "projection-float32", put(2, lambda p: p.float()), "projection"),
    RawBad("forward", "projection-rank3", put(2, lambda p: p[:, 0]), "projection"),
    RawBad("forward", "depth_bins-B+1", put(3, grow(0)), "depth_bins"),
    RawBad("forward", "depth_bins-float32", put(3, lambda b: b.float()), "depth_bins"),
    RawBad("forward", "depth_bins-rank1", put(3, lambda b: b[0]), "depth_bins"),
    RawBad("forward", "border=-1", put(4, -1), "border"),
    RawBad("forward", "border=2**31", put(4, 2**31), "border"),
    RawBad("forward", "border=2**62", put(4, 2**62), "border"),
    RawBad("forward", "border=-2**63", put(4, -(2**63)), "border"),
    RawBad("backward", "grad_cost-D-1", put(0, lambda g: g[:, :-1]), "grad_cost"),
    RawBad("backward", "grad_cost-rank3", put(0, lambda g: g[0]), "grad_cost"),
    RawBad("backward", "grad_cost-dtype", put(0, lambda g: g.float()), "grad_cost"),
    RawBad("backward", "sources-W+1", put(2, grow(3)), "sources"),
    RawBad("backward", "depth_bins-rank1", put(4, lambda b: b[0]), "depth_bins"),
    RawBad("backward", "count-float", put(5, lambda c: c.float()), "count"),
    RawBad("backward", "count-int64", put(5, lambda c: c.long()), "count"),
    RawBad("backward", "count-H-1", put(5, lambda c: c[:, :, :-1]), "count"),
    RawBad("backward", "border=-1", put(6, -1), "border"),
    RawBad("backward", "border=2**31", put(6, 2**31), "border"),
]

COST_VOLUME = OpSpec(
    name="cost_volume",
    build=cost_volume_build,
    differentiable=("target", "sources"),
    raw_forward=cost_volume_raw,
    raw_backward=cost_volume_raw_backward,
    raw_forward_tensors=("target", "sources", "projection", "depth_bins"),
    raw_backward_tensors=("grad_cost", "target", "sources", "projection", "depth_bins", "count"),
    raw_grad_args=(0, 1),
    variants={
        "opcheck": {
            "S2": {"S": 2, "C": 3, "H": 6, "W": 7, "D": 3},
            "S2-manydepth": {"S": 2, "C": 3, "H": 6, "W": 7, "D": 3, "rules": "manydepth"},
        },
        "raw": {"S2": {"S": 2, "C": 3, "H": 6, "W": 8, "D": 4}},
        "compile": {"S2": {"S": 2, "C": 4, "H": 8, "W": 10, "D": 5}},
        "gradcheck": {
            "S1": {"B": 2, "S": 1, "C": 3, "H": 6, "W": 7, "D": 4, "border": 1, "seed": 1},
            "S2": {"B": 2, "S": 2, "C": 3, "H": 6, "W": 7, "D": 4, "border": 1, "seed": 2},
            # test_cost_volume_manydepth's make_case(B=1, S=2, C=2, h=8, w=9, D=3, seed=7)
            "manydepth": dict(
                B=1, S=2, C=2, H=8, W=9, D=3, seed=7, bins_range=(0.3, 12.0), rules="manydepth"
            ),
        },
        "threads": {
            "S2": {"B": 2, "S": 2, "C": 16, "H": 24, "W": 32, "D": 12},
            "S2-manydepth": dict(B=2, S=2, C=16, H=24, W=32, D=12, rules="manydepth"),
        },
        "float32": {
            "basic": {},
            "three_views": {"S": 3},
            "noncontiguous": {"S": 2, "noncontiguous": True},
            "many_channels": {"B": 1, "C": 67, "H": 6, "W": 8, "D": 4},
            # test_cost_volume_manydepth's make_case(S=2, seed=8), cast to float32
            "manydepth": dict(
                S=2, C=6, H=12, W=16, D=24, seed=8, bins_range=(0.3, 12.0), rules="manydepth"
            )
            | {"float64_draws": True},
        },
        "second_order": {"tiny": {"B": 1, "S": 1, "C": 2, "H": 4, "W": 5, "D": 2, "border": 0}},
        "layouts": {"k_source": {"S": 2, "C": 2, "H": 5, "W": 6, "D": 3, "k_source": True}},
        "matrices": {
            "k_source": {"B": 3, "S": 2, "C": 2, "H": 5, "W": 6, "D": 3, "k_source": True}
        },
    },
    # Piecewise linear in the features: finite differences are exact to rounding.
    gradcheck={"eps": 1e-6, "atol": 1e-8, "rtol": 1e-6},
    float32=(1e-5, 1e-6),
    compile_loss=cost_volume_compile_loss,
    bad_base=cost_volume_bad_base,
    bad=COST_VOLUME_BAD,
    raw_bad=COST_VOLUME_RAW_BAD,
    matrices=("K", "K_source", "T"),
)


# backproject_warp -------------------------------------------------------------


def warp_build(dtype=torch.float64, padding="border", **kwargs):
    source, depth, K, T, extra = warp_case(dtype=dtype, **kwargs)
    return Case({"source": source, "depth": depth, "K": K, "T": T, **extra}, {"padding": padding})


def warp_raw(case):
    i = {k: v.detach() for k, v in case.inputs.items()}
    K_source = i.get("K_source", i["K"])
    projection = projection_matrices("test", i["K"], K_source[:, None], i["T"][:, None])
    return [
        i["source"].contiguous(),
        i["depth"][:, 0].contiguous(),
        projection[:, 0].contiguous(),
        case.options["padding"],
    ]


def warp_raw_backward(case):
    args = warp_raw(case)
    warped, _ = torch.ops.mfdgeo.backproject_warp_forward(*args)
    return [seeded_randn(warped.shape, warped.dtype), *args]


def warp_compile_loss(outputs, case):
    warped, valid = outputs
    return (warped.square() * valid).sum(), warped, valid


def warp_bad_base():
    B, C, H, W = 2, 3, 6, 8
    inputs = {
        "source": torch.randn(B, C, H, W),
        "depth": torch.rand(B, 1, H, W) + 1,
        "K": torch.tensor([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]),
        "T": torch.eye(4).expand(B, 4, 4),
    }
    return Case(inputs)


WARP_BAD = [
    ({"source": torch.randn(3, 6, 8)}, "source", "[B, C, H, W]", "[3, 6, 8]"),
    ({"source": torch.randint(0, 9, (2, 3, 6, 8))}, "source", "floating", "torch.int64"),
    ({"depth": torch.rand(2, 6, 8)}, "depth", "[2, 1, 6, 8]", "[2, 6, 8]"),
    ({"depth": torch.rand(2, 1, 6, 9)}, "depth", "[2, 1, 6, 8]", "[2, 1, 6, 9]"),
    ({"depth": torch.rand(2, 1, 6, 8, dtype=torch.float64)}, "depth", "dtype", "torch.float64"),
    ({"K": torch.randn(2, 2, 3)}, "K", "[2, 3, 3] or [2, 4, 4]", "[2, 2, 3]"),
    # Singular with focal lengths that pass the focal-length check (a zero K fails that first).
    ({"K": torch.tensor([[5.0, 5, 4], [5, 5, 3], [0, 0, 1]])}, "K", "singular", ""),
    ({"K_source": torch.eye(3).expand(3, 3, 3)}, "K_source", "[2, 3, 3]", "[3, 3, 3]"),
    ({"T": torch.eye(4).expand(2, 1, 4, 4)}, "T", "[2, 4, 4]", "[2, 1, 4, 4]"),
    ({"T": torch.eye(4)}, "T", "[2, 4, 4]", "[4, 4]"),
    ({"padding": "reflection"}, "padding", "('zeros', 'border')", "'reflection'"),
    ({"backend": "gpu"}, "backend", "one of", "'gpu'"),
]

WARP_RAW_BAD = [
    RawBad("forward", "source-rank3", put(0, lambda s: s[0]), "source"),
    RawBad("forward", "depth-H+1", put(1, grow(1)), "depth"),
    RawBad("forward", "depth-dtype", put(1, lambda d: d.float()), "depth"),
    RawBad("forward", "depth-rank4", put(1, lambda d: d[:, None]), "depth"),
    RawBad("forward", "projection-float32", put(2, lambda p: p.float()), "projection"),
    RawBad("forward", "projection-B+1", put(2, grow(0)), "projection"),
    RawBad("forward", "projection-rank4", put(2, lambda p: p[:, None]), "projection"),
    RawBad("forward", "padding", put(3, "mirror"), "padding"),
    RawBad("backward", "grad_warped-C+1", put(0, grow(1)), "grad_warped"),
    RawBad("backward", "grad_warped-rank3", put(0, lambda g: g[0]), "grad_warped"),
    RawBad("backward", "grad_warped-dtype", put(0, lambda g: g.float()), "grad_warped"),
    RawBad("backward", "depth-W+1", put(2, grow(2)), "depth"),
    RawBad("backward", "padding", put(4, "mirror"), "padding"),
]

BACKPROJECT_WARP = OpSpec(
    name="backproject_warp",
    build=warp_build,
    differentiable=("source", "depth", "K", "T", "K_source"),
    raw_forward=warp_raw,
    raw_backward=warp_raw_backward,
    raw_forward_tensors=("source", "depth", "projection"),
    raw_backward_tensors=("grad_warped", "source", "depth", "projection"),
    raw_grad_args=(0, 1, 2),
    variants={
        "opcheck": {
            "border": {"B": 2, "C": 2, "H": 5, "W": 6, "padding": "border"},
            "zeros": {"B": 2, "C": 2, "H": 5, "W": 6, "padding": "zeros"},
        },
        "raw": {"basic": {"B": 2, "C": 3, "H": 6, "W": 8}},
        "compile": {"zeros": {"B": 2, "C": 3, "H": 8, "W": 10, "padding": "zeros"}},
        "gradcheck": {
            "border": {"B": 2, "C": 2, "H": 5, "W": 6, "seed": 3, "max_translation": 1.0},
            "zeros": dict(B=2, C=2, H=5, W=6, seed=3, max_translation=1.0, padding="zeros"),
            "k_source": {"B": 1, "C": 2, "H": 5, "W": 6, "seed": 4, "k_source": True},
        },
        "threads": {
            "border": {"B": 2, "C": 3, "H": 40, "W": 56, "max_translation": 1.0},
            "zeros": {"B": 2, "C": 3, "H": 40, "W": 56, "max_translation": 1.0, "padding": "zeros"},
        },
        "float32": {
            "basic": {},
            "large_motion": {"max_angle": 0.8, "max_translation": 2.0, "depth_range": (1.0, 10.0)},
            "k_source": {"k_source": True},
        },
        "second_order": {"tiny": {"B": 1, "C": 2, "H": 4, "W": 5}},
        "layouts": {"k_source": {"B": 2, "C": 2, "H": 5, "W": 6, "k_source": True}},
        "matrices": {"k_source": {"B": 3, "C": 2, "H": 5, "W": 6, "k_source": True}},
    },
    gradcheck={"eps": 1e-6, "atol": 1e-7, "rtol": 1e-5},
    float32=(1e-5, 1e-5),
    compile_loss=warp_compile_loss,
    bad_base=warp_bad_base,
    bad=WARP_BAD,
    raw_bad=WARP_RAW_BAD,
    matrices=("K", "K_source", "T"),
)


# ssim and photometric_error ------------------------------------------------------


def ssim_build(dtype=torch.float64, shape=(2, 3, 9, 13), seed=0):
    x, y = images(shape, dtype=dtype, seed=seed)
    return Case({"x": x, "y": y})


def ssim_raw(case):
    return [case.inputs["x"].detach().contiguous(), case.inputs["y"].detach().contiguous()]


def ssim_raw_backward(case):
    x, y = ssim_raw(case)
    return [seeded_randn(x.shape, x.dtype), x, y]


def pe_build(dtype=torch.float64, shape=(2, 3, 9, 13), seed=0, alpha=0.85):
    target, reconstructed = images(shape, dtype=dtype, seed=seed)
    return Case({"target": target, "reconstructed": reconstructed}, {"alpha": alpha})


def pe_raw(case):
    i = case.inputs
    return [i["target"].detach().contiguous(), i["reconstructed"].detach().contiguous()] + [
        case.options["alpha"]
    ]


def pe_raw_backward(case):
    target, reconstructed, alpha = pe_raw(case)
    B, _, H, W = target.shape
    return [seeded_randn((B, 1, H, W), target.dtype), target, reconstructed, alpha]


def sum_loss(outputs, case):
    (out,) = outputs
    return out.sum() + out.square().mean(), out


def image_bad_base(names):
    def base():
        return Case(dict(zip(names, (torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 5)), strict=True)))

    return base


SSIM_BAD = [
    ({"x": torch.rand(3, 4, 5)}, "x", "[B, C, H, W]", "[3, 4, 5]"),
    ({"y": torch.rand(2, 3, 4, 6)}, "y", "[2, 3, 4, 5]", "[2, 3, 4, 6]"),
    (
        {"x": torch.rand(2, 3, 1, 5), "y": torch.rand(2, 3, 1, 5)},
        "x",
        "H >= 2 and W >= 2",
        "[2, 3, 1, 5]",
    ),
    ({"y": torch.rand(2, 3, 4, 5, dtype=torch.float64)}, "y", "dtype", "torch.float64"),
    ({"x": torch.randint(0, 5, (2, 3, 4, 5))}, "x", "floating", "torch.int64"),
    ({"backend": "fast"}, "backend", "one of", "'fast'"),
]

PE_BAD = [
    (
        {"target": torch.rand(2, 3, 4, 1), "reconstructed": torch.rand(2, 3, 4, 1)},
        "target",
        "W >= 2",
        "[2, 3, 4, 1]",
    ),
    ({"reconstructed": torch.rand(2, 1, 4, 5)}, "reconstructed", "[2, 3, 4, 5]", "[2, 1, 4, 5]"),
    (
        {"target": torch.rand(2, 0, 4, 5), "reconstructed": torch.rand(2, 0, 4, 5)},
        "target",
        "C >= 1",
        "[2, 0, 4, 5]",
    ),
    ({"alpha": 1.5}, "alpha", "[0, 1]", "1.5"),
    ({"alpha": -1}, "alpha", "[0, 1]", "-1"),
    ({"alpha": 5}, "alpha", "[0, 1]", "5"),
    ({"alpha": float("nan")}, "alpha", "[0, 1]", "nan"),
    ({"alpha": "0.85"}, "alpha", "[0, 1]", "'0.85'"),
    ({"backend": "fast"}, "backend", "one of", "'fast'"),
]

SSIM_RAW_BAD = [
    RawBad("forward", "x-rank3", put(0, lambda x: x[0]), "x"),
    RawBad("forward", "y-W+1", put(1, grow(3)), "y"),
    RawBad("forward", "y-dtype", put(1, lambda y: y.float()), "y"),
    RawBad("forward", "H=1", put_all((0, 1), lambda t: t[:, :, :1]), "x"),
    RawBad("forward", "float16", put_all((0, 1), lambda t: t.half()), "x"),
    RawBad("backward", "grad_loss-W-1", put(0, lambda g: g[..., :-1]), "grad_loss"),
    RawBad("backward", "grad_loss-dtype", put(0, lambda g: g.float()), "grad_loss"),
    RawBad("backward", "y-H+1", put(2, grow(2)), "y"),
]

PE_RAW_BAD = [
    RawBad("forward", "target-rank3", put(0, lambda t: t[0]), "target"),
    RawBad("forward", "reconstructed-C-1", put(1, lambda r: r[:, 1:]), "reconstructed"),
    RawBad("forward", "reconstructed-dtype", put(1, lambda r: r.float()), "reconstructed"),
    RawBad("forward", "W=1", put_all((0, 1), lambda t: t[..., :1]), "target"),
    RawBad(
        "backward", "grad_error-C=3", put(0, lambda g: g.expand(-1, 3, -1, -1) + 0), "grad_error"
    ),
    RawBad("backward", "grad_error-dtype", put(0, lambda g: g.float()), "grad_error"),
    RawBad("backward", "reconstructed-H+1", put(2, grow(2)), "reconstructed"),
] + [
    RawBad(kind, f"alpha={alpha}", put(index, alpha), "alpha")
    for kind, index in (("forward", 2), ("backward", 3))
    for alpha in (float("nan"), 5.0, -1.0, float("inf"))
]

IMAGE_VARIANTS = {
    "opcheck": {"basic": {"shape": (2, 2, 5, 6)}},
    "raw": {"basic": {"shape": (2, 3, 4, 5)}},
    "compile": {"basic": {"shape": (2, 3, 6, 7)}},
    "gradcheck": {"basic": {"shape": (2, 2, 5, 6), "seed": 4}},
    "threads": {"basic": {"shape": (2, 3, 32, 48)}},
    "float32": {"basic": {"shape": (2, 3, 24, 40)}},
    "second_order": {"tiny": {"shape": (1, 2, 3, 4)}},
    "layouts": {"basic": {"shape": (2, 2, 4, 5)}},
}

SSIM = OpSpec(
    name="ssim",
    build=ssim_build,
    differentiable=("x", "y"),
    raw_forward=ssim_raw,
    raw_backward=ssim_raw_backward,
    raw_forward_tensors=("x", "y"),
    raw_backward_tensors=("grad_loss", "x", "y"),
    raw_grad_args=(0, 1),
    variants=IMAGE_VARIANTS,
    gradcheck={"atol": 1e-8},
    float32=(1e-4, 1e-5),
    compile_loss=sum_loss,
    bad_base=image_bad_base(("x", "y")),
    bad=SSIM_BAD,
    raw_bad=SSIM_RAW_BAD,
)

PHOTOMETRIC_ERROR = OpSpec(
    name="photometric_error",
    build=pe_build,
    differentiable=("target", "reconstructed"),
    raw_forward=pe_raw,
    raw_backward=pe_raw_backward,
    raw_forward_tensors=("target", "reconstructed"),
    raw_backward_tensors=("grad_error", "target", "reconstructed"),
    raw_grad_args=(0, 1),
    variants={
        **IMAGE_VARIANTS,
        "gradcheck": {
            "alpha=0.7": {"shape": (2, 2, 5, 6), "seed": 4, "alpha": 0.7},
            "alpha=0": {"shape": (1, 2, 4, 5), "seed": 5, "alpha": 0.0},
            "alpha=1": {"shape": (1, 2, 4, 5), "seed": 6, "alpha": 1.0},
        },
    },
    gradcheck={"atol": 1e-8},
    float32=(1e-4, 1e-5),
    compile_loss=sum_loss,
    bad_base=image_bad_base(("target", "reconstructed")),
    bad=PE_BAD,
    raw_bad=PE_RAW_BAD,
)

OPS = {spec.name: spec for spec in (COST_VOLUME, BACKPROJECT_WARP, SSIM, PHOTOMETRIC_ERROR)}


def grid(check, backends=BACKEND_NAMES, ops_=None):
    """pytest params (op, variant, backend) over the table for ``check``."""
    params = []
    for spec in OPS.values() if ops_ is None else [OPS[n] for n in ops_]:
        for variant in spec.variants.get(check, {}):
            for backend in backends:
                params.append(
                    pytest.param(
                        spec.name,
                        variant,
                        backend,
                        marks=backend_marks(backend),
                        id=f"{spec.name}-{variant}-{backend}",
                    )
                )
    return params


def build(op, check, variant, **overrides):
    """The op's spec and the case of ``variant`` of ``check``. A variant with
    ``float64_draws`` draws its values in float64 whatever the dtype asked
    for, and casts them (as ManyDepth's float32 case always did)."""
    spec = OPS[op]
    kwargs = {**spec.variants[check][variant], **overrides}
    dtype = kwargs.pop("dtype", torch.float64)
    if kwargs.pop("float64_draws", False):
        return spec, spec.build(**kwargs).map(lambda t: t.to(dtype))
    return spec, spec.build(dtype=dtype, **kwargs)


def raw_op(op, kind):
    return getattr(torch.ops.mfdgeo, f"{op}_{kind}").default


# --- registration ------------------------------------------------------------------


@requires_cpp
@pytest.mark.parametrize("requires_grad", [False, True])
@pytest.mark.parametrize("op,variant", [p.values[:2] for p in grid("opcheck", ("cpp",))])
def test_opcheck_forward(op, variant, requires_grad):
    spec, case = build(op, "opcheck", variant)
    args = spec.raw_forward(case)
    for index in spec.raw_grad_args:
        args[index] = args[index].requires_grad_(requires_grad)
    torch.library.opcheck(raw_op(op, "forward"), tuple(args))


@requires_cpp
@pytest.mark.parametrize("op,variant", [p.values[:2] for p in grid("opcheck", ("cpp",))])
def test_opcheck_backward(op, variant):
    spec, case = build(op, "opcheck", variant)
    torch.library.opcheck(raw_op(op, "backward"), tuple(spec.raw_backward(case)))


# The kernels' registration (fakes, autograd) under AOT autograd and inductor;
# the reference, plain torch ops, under dynamo's own tracing ("eager": a
# data-dependent check or .item() would break the full graph). Inductor on the
# reference would test torch's code generation, at tens of seconds a graph
# when its cache is cold.
COMPILE_GRID = [
    pytest.param(*p.values, compiler, marks=p.marks, id=f"{p.id}-{compiler}")
    for p in grid("compile")
    for compiler in (("aot_eager", "inductor") if p.values[2] == "cpp" else ("eager",))
]


@pytest.mark.slow
@pytest.mark.parametrize("op,variant,backend,compiler", COMPILE_GRID)
def test_torch_compile_fullgraph(op, variant, backend, compiler):
    spec, case = build(op, "compile", variant)
    names = spec.differentiable_in(case)

    def loss(*tensors):
        outputs = call(op, case.with_inputs(**dict(zip(names, tensors, strict=True))), backend)
        return spec.compile_loss(outputs, case)

    torch._dynamo.reset()
    compiled = torch.compile(loss, fullgraph=True, backend=compiler)
    results = []
    for fn in (loss, compiled):
        _, xs = leaves(case, names)
        value, *outputs = fn(*xs)
        grads = torch.autograd.grad(value, xs)
        results.append([value, *outputs, *grads])
    assert all(g.abs().sum() > 0 for g in results[0][-len(names) :])
    for eager, traced in zip(*results, strict=True):
        torch.testing.assert_close(traced, eager, rtol=1e-12, atol=1e-12)


# --- gradients ------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("op,variant,backend", grid("gradcheck"))
def test_gradcheck(op, variant, backend, threads):
    # One thread: on a shared machine each multi-threaded call of this size
    # can wait for a descheduled sibling thread, and gradcheck makes thousands
    # (40x slower under load). test_threads_agree holds the two-thread
    # backward to the one-thread one.
    threads(1)
    spec, case = build(op, "gradcheck", variant)
    names = spec.differentiable_in(case)
    case, xs = leaves(case, names)

    def fn(*tensors):
        outputs = call(op, case.with_inputs(**dict(zip(names, tensors, strict=True))), backend)
        return tuple(out for out in outputs if out.is_floating_point())

    assert torch.autograd.gradcheck(fn, tuple(xs), **spec.gradcheck)


@pytest.mark.parametrize("op,variant,backend", grid("second_order"))
def test_second_order_gradients(op, variant, backend, threads):
    threads(1)  # as test_gradcheck: gradgradcheck makes thousands of small calls
    spec, case = build(op, "second_order", variant)
    names = spec.differentiable_in(case)
    case, xs = leaves(case, names)

    def fn(*tensors):
        outputs = call(op, case.with_inputs(**dict(zip(names, tensors, strict=True))), backend)
        return tuple(out for out in outputs if out.is_floating_point())

    if backend == "reference":  # autograd through plain torch ops: second order works
        assert torch.autograd.gradgradcheck(fn, tuple(xs), eps=1e-6, atol=1e-6, rtol=1e-4)
        return
    # A first-order backward with create_graph=True still gives the gradient...
    _, plain = forward_and_gradients(spec, case, backend)
    _, graph = forward_and_gradients(spec, case, backend, create_graph=True)
    for a, b in zip(plain, graph, strict=True):
        assert torch.equal(a, b.detach())
    assert any(g.abs().sum() > 0 for g in plain)
    # ...but differentiating that gradient is refused, not silently wrong.
    with pytest.raises(NotImplementedError, match="second-order"):
        sum((g * g).sum() for g in graph).backward()
    with pytest.raises(NotImplementedError, match="second-order"):
        torch.autograd.gradgradcheck(fn, tuple(xs))


# --- threads --------------------------------------------------------------------------


# The kernels' contracts (their own parallel loops and reductions); the
# reference is plain torch.
@pytest.mark.parametrize("op,variant,backend", grid("threads", ("cpp",)))
def test_backward_is_bitwise_deterministic(op, variant, backend, threads):
    threads(2)
    spec, case = build(op, "threads", variant, dtype=torch.float32)
    runs = [forward_and_gradients(spec, case, backend) for _ in range(3)]
    outputs, grads = runs[0]
    assert all(g.abs().sum() > 0 for g in grads)
    for other_outputs, other_grads in runs[1:]:
        for a, b in zip(outputs + grads, other_outputs + other_grads, strict=True):
            assert torch.equal(a, b)


@pytest.mark.parametrize("op,variant,backend", grid("threads", ("cpp",)))
def test_threads_agree(op, variant, backend, threads):
    """One and two threads give the same forward and, up to the order of
    the sums, the same gradients (float64)."""
    spec, case = build(op, "threads", variant)
    threads(1)
    outputs1, grads1 = forward_and_gradients(spec, case, backend)
    threads(2)
    outputs2, grads2 = forward_and_gradients(spec, case, backend)
    for a, b in zip(outputs1, outputs2, strict=True):
        assert torch.equal(a, b)
    for name, a, b in zip(spec.differentiable_in(case), grads1, grads2, strict=True):
        assert a.abs().sum() > 0, name
        assert_close_to_scale(b, a, 1e-12, name)


# --- precision ------------------------------------------------------------------------


@pytest.mark.parametrize("op,variant,backend", grid("float32"))
def test_float32_matches_float64_reference(op, variant, backend):
    spec, case = build(op, "float32", variant, dtype=torch.float32)
    outputs = call(op, case, backend)
    expected = call(op, case.map(lambda t: t.double()), "reference")
    discrete = [(o, e) for o, e in zip(outputs, expected, strict=True) if not e.is_floating_point()]
    agree = torch.ones((), dtype=torch.bool)
    for out, ref in discrete:
        assert out.dtype == ref.dtype
        if backend == "cpp":  # the kernels compute geometry in float64 for any feature dtype
            assert torch.equal(out, ref)
        else:  # float32 geometry may put the odd match on the other side of a border
            assert (out == ref).float().mean() > 0.999
        agree = agree & (out == ref)
    for out, ref in zip(outputs, expected, strict=True):
        if ref.is_floating_point():
            assert out.dtype == torch.float32
            mask = agree.expand_as(ref)
            assert mask.float().mean() > 0.999
            rtol, atol = spec.float32
            torch.testing.assert_close(out.double()[mask], ref[mask], rtol=rtol, atol=atol)


# --- input checks: the public ops ------------------------------------------------------


def bad_grid():
    params = []
    for spec in OPS.values():
        for index, (changes, name, _, _) in enumerate(spec.bad):
            backends = ("any",) if "backend" in changes else BACKEND_NAMES
            for backend in backends:
                params.append(
                    pytest.param(
                        spec.name,
                        index,
                        backend,
                        marks=backend_marks(backend),
                        id=f"{spec.name}-{name}-{index}-{backend}",
                    )
                )
    return params


@pytest.mark.parametrize("op,index,backend", bad_grid())
def test_bad_input_raises_value_error_naming_the_argument(op, index, backend):
    spec = OPS[op]
    changes, name, expected, got = spec.bad[index]
    case = spec.bad_base()
    changes = dict(changes)
    backend = changes.pop("backend", backend)
    for key, value in changes.items():
        if key in case.inputs or isinstance(value, torch.Tensor) or key.startswith("K"):
            case.inputs[key] = value
        else:
            case.options[key] = value
    with pytest.raises(ValueError) as info:
        call(op, case, backend)
    message = str(info.value)
    assert message.startswith(f"{op}: ")
    assert f"'{name}'" in message
    assert expected in message
    assert got in message


def layout_grid():
    params = []
    for spec in OPS.values():
        ((variant, kwargs),) = spec.variants["layouts"].items()
        names = list(spec.build(**kwargs).inputs)
        for name in names:
            for layout in ("sparse", "mkldnn"):
                marks = []
                if layout == "mkldnn" and not torch.backends.mkldnn.is_available():
                    marks = [pytest.mark.skip(reason="this torch build has no mkldnn")]
                for backend in BACKEND_NAMES:
                    params.append(
                        pytest.param(
                            spec.name,
                            name,
                            layout,
                            backend,
                            marks=marks + backend_marks(backend),
                            id=f"{spec.name}-{name}-{layout}-{backend}",
                        )
                    )
    return params


@pytest.mark.parametrize("op,name,layout,backend", layout_grid())
def test_non_strided_layouts_raise_value_error(op, name, layout, backend):
    spec = OPS[op]
    ((_, kwargs),) = spec.variants["layouts"].items()
    case = spec.build(dtype=torch.float32, **kwargs)  # mkldnn holds float32
    tensor = case.inputs[name]
    tensor = tensor.to_sparse() if layout == "sparse" else tensor.contiguous().to_mkldnn()
    with pytest.raises(ValueError, match=re.escape(f"{op}: argument '{name}' must be a dense")):
        call(op, case.with_inputs(**{name: tensor}), backend)


MATRIX_GRID = [
    pytest.param(op, name, value, backend, marks=backend_marks(backend))
    for op in ("cost_volume", "backproject_warp")
    for name in OPS[op].matrices
    for value in (float("nan"), float("inf"), -float("inf"))
    for backend in BACKEND_NAMES
]


@pytest.mark.parametrize("op,name,value,backend", MATRIX_GRID)
def test_non_finite_matrices_raise_value_error_naming_the_batch_index(op, name, value, backend):
    spec = OPS[op]
    ((_, kwargs),) = spec.variants["matrices"].items()
    case = spec.build(**kwargs)
    matrix = case.inputs[name].clone()
    # Sample 1 of 3; the last view of a [B, S, 3, 3] or [B, S, 4, 4] input.
    matrix[(1,) + (-1,) * (matrix.dim() - 3) + (0, 2)] = value
    message = f"{op}: argument '{name}' must be finite, got NaN or inf at batch index 1"
    with pytest.raises(ValueError, match=re.escape(message)):
        call(op, case.with_inputs(**{name: matrix}), backend)


@pytest.mark.parametrize(
    "backend", [pytest.param(b, marks=backend_marks(b)) for b in BACKEND_NAMES]
)
@pytest.mark.parametrize("op", ["cost_volume", "backproject_warp"])
def test_non_finite_shared_intrinsics_name_batch_index_0(op, backend):
    spec = OPS[op]
    ((_, kwargs),) = spec.variants["matrices"].items()
    case = spec.build(**kwargs)
    K = torch.eye(4, dtype=torch.float64)
    K[1, 1] = float("nan")
    message = f"{op}: argument 'K' must be finite, got NaN or inf at batch index 0"
    with pytest.raises(ValueError, match=re.escape(message)):
        call(op, case.with_inputs(K=K), backend)


@pytest.mark.parametrize("op", list(OPS))
@requires_cpp
def test_cpp_backend_refuses_dtypes_it_does_not_run(op):
    spec, case = build(op, "opcheck", next(iter(OPS[op].variants["opcheck"])))
    with pytest.raises(
        ValueError, match=re.escape(f"{op}: backend='cpp' is not available") + ".*float16"
    ):
        call(op, case.map(lambda t: t.half()), "cpp")


@pytest.mark.parametrize("op", list(OPS))
def test_auto_backend_sends_other_dtypes_to_the_reference(op):
    spec, case = build(op, "opcheck", next(iter(OPS[op].variants["opcheck"])))
    case = case.map(lambda t: t.bfloat16())
    outputs = call(op, case, "auto")
    expected = call(op, case, "reference")
    assert outputs[0].dtype == torch.bfloat16
    for out, ref in zip(outputs, expected, strict=True):
        assert torch.equal(out, ref)


def meta_grid():
    return [
        pytest.param(op, variant, backend, id=f"{op}-{variant}-{backend}")
        for op, variant, _ in (p.values for p in grid("opcheck", ("any",)))
        for backend in ("auto", "reference", "cpp")
    ]


@pytest.mark.parametrize("op,variant,backend", meta_grid())
def test_public_op_on_meta_tensors(op, variant, backend):
    spec, case = build(op, "opcheck", variant)
    expected = call(op, case, "reference")
    meta = case.map(lambda t: t.to("meta"))
    if backend == "cpp":
        with pytest.raises(ValueError, match=re.escape(f"{op}: backend='cpp' is not available")):
            call(op, meta, backend)
        return
    outputs = call(op, meta, backend)  # the reference: shapes without values
    assert len(outputs) == len(expected)
    for out, ref in zip(outputs, expected, strict=True):
        assert out.device.type == "meta"
        assert out.shape == ref.shape and out.dtype == ref.dtype


# --- input checks: the raw ops (the kernels and their fakes) ---------------------------


def raw_bad_grid():
    return [
        pytest.param(
            spec.name,
            index,
            device,
            marks=requires_cpp,
            id=f"{spec.name}-{bad.kind}-{bad.id}-{device}",
        )
        for spec in OPS.values()
        for index, bad in enumerate(spec.raw_bad)
        for device in ("cpu", "meta")
    ]


def raw_args(spec, kind):
    ((_, kwargs),) = spec.variants["raw"].items()
    case = spec.build(**kwargs)
    return spec.raw_forward(case) if kind == "forward" else spec.raw_backward(case)


def to_meta(args):
    return [a.to("meta") if isinstance(a, torch.Tensor) else a for a in args]


@pytest.mark.parametrize("op,index,device", raw_bad_grid())
def test_raw_op_bad_input_raises_value_error(op, index, device):
    """The kernels check their arguments (cpu), and so do the fakes (meta,
    also what torch.compile and opcheck run): a ValueError naming the
    argument, never an IndexError, a dispatcher error or a crash."""
    spec = OPS[op]
    bad = spec.raw_bad[index]
    args = raw_args(spec, bad.kind)
    bad.edit(args)
    if device == "meta":
        args = to_meta(args)
    with pytest.raises(ValueError, match=re.escape(f"argument '{bad.name}'")):
        raw_op(op, bad.kind)(*args)


def one_meta_grid():
    return [
        pytest.param(spec.name, kind, index, marks=requires_cpp, id=f"{spec.name}-{kind}-{name}")
        for spec in OPS.values()
        for kind, names in (
            ("forward", spec.raw_forward_tensors),
            ("backward", spec.raw_backward_tensors),
        )
        for index, name in enumerate(names)
    ]


@pytest.mark.parametrize("op,kind,index", one_meta_grid())
def test_raw_op_with_one_meta_argument_raises_value_error(op, kind, index):
    """A meta tensor among CPU ones routes the call to the fake, which used
    to return uninitialised CPU memory."""
    spec = OPS[op]
    args = raw_args(spec, kind)
    positions = [i for i, a in enumerate(args) if isinstance(a, torch.Tensor)]
    names = spec.raw_forward_tensors if kind == "forward" else spec.raw_backward_tensors
    assert len(positions) == len(names)
    args[positions[index]] = args[positions[index]].to("meta")
    with pytest.raises(
        ValueError, match=r"must be on the device of .*(got meta|\(meta\), got cpu)"
    ):
        raw_op(op, kind)(*args)


@requires_cpp
@pytest.mark.parametrize("kind", ["forward", "backward"])
@pytest.mark.parametrize("op", list(OPS))
def test_raw_op_on_meta_returns_meta_outputs_like_the_kernel(op, kind):
    spec = OPS[op]
    args = raw_args(spec, kind)
    expected = raw_op(op, kind)(*args)
    outputs = raw_op(op, kind)(*to_meta(args))
    expected = expected if isinstance(expected, tuple) else (expected,)
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    assert len(outputs) == len(expected)
    for out, ref in zip(outputs, expected, strict=True):
        assert out.device.type == "meta"
        assert out.shape == ref.shape and out.dtype == ref.dtype


# --- backend parity: zero-size inputs ------------------------------------------------------

# (op, id, build kwargs, expected: "result" or the text of the ValueError)
ZERO_SIZE = [
    ("cost_volume", "B=0", {"B": 0, "S": 2, "H": 5, "W": 6, "D": 3}, "result"),
    ("cost_volume", "H=0", {"S": 2, "H": 0, "W": 6, "D": 3}, "result"),
    ("cost_volume", "W=0", {"S": 1, "H": 5, "W": 0, "D": 3}, "result"),
    ("cost_volume", "H=0-W=0", {"H": 0, "W": 0, "D": 3, "border": 0}, "result"),
    ("cost_volume", "C=0", {"C": 0, "H": 5, "W": 6, "D": 3}, "C >= 1"),
    ("cost_volume", "D=0", {"H": 5, "W": 6, "D": 0}, "D >= 1"),
    ("backproject_warp", "B=0", {"B": 0, "H": 5, "W": 6}, "result"),
    ("backproject_warp", "C=0", {"C": 0, "H": 5, "W": 6}, "result"),
    ("backproject_warp", "H=0", {"H": 0, "W": 6}, "result"),
    ("backproject_warp", "W=0", {"H": 5, "W": 0}, "result"),
    ("ssim", "B=0", {"shape": (0, 3, 6, 8)}, "result"),
    ("ssim", "C=0", {"shape": (2, 0, 6, 8)}, "result"),
    ("ssim", "H=0", {"shape": (2, 3, 0, 8)}, "H >= 2 and W >= 2"),
    ("photometric_error", "B=0", {"shape": (0, 3, 6, 8)}, "result"),
    ("photometric_error", "C=0", {"shape": (2, 0, 6, 8)}, "C >= 1"),
    ("photometric_error", "W=0", {"shape": (2, 3, 6, 0)}, "H >= 2 and W >= 2"),
]


def zero_size_answer(spec, case, backend):
    try:
        outputs, grads = forward_and_gradients(spec, case, backend)
    except ValueError as error:
        return str(error)
    return outputs, grads


@requires_cpp
@pytest.mark.parametrize(
    "op,kwargs,expected", [pytest.param(*z[:1], *z[2:], id=f"{z[0]}-{z[1]}") for z in ZERO_SIZE]
)
def test_zero_size_inputs_get_the_same_answer_from_both_backends(op, kwargs, expected):
    spec = OPS[op]
    case = spec.build(**kwargs)
    if "K" in case.inputs:  # intrinsics of a non-empty image: K of a 0-pixel side is singular
        case.inputs["K"] = intrinsics(5, 6).expand(case.inputs["K"].shape[0], 3, 3)
    cpp = zero_size_answer(spec, case, "cpp")
    reference = zero_size_answer(spec, case, "reference")
    if expected != "result":
        assert isinstance(cpp, str) and expected in cpp
        assert cpp == reference
        return
    assert not isinstance(cpp, str), cpp
    assert not isinstance(reference, str), reference
    (outputs, grads), (ref_outputs, ref_grads) = cpp, reference
    assert outputs[0].numel() == 0
    for a, b in zip(outputs + grads, ref_outputs + ref_grads, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype and a.device == b.device
        assert torch.equal(a, b)
    for name, grad in zip(spec.differentiable_in(case), grads, strict=True):
        assert grad.shape == case.inputs[name].shape


def test_every_op_is_in_the_table():
    """A new op must join the harness: every public op with a C++ kernel pair."""
    from mfdgeo.ops import _registration

    declared = {op.name for op in _registration.DECLARED}
    assert declared == set(OPS)
