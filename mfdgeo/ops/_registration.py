"""Registers every C++ op pair ``mfdgeo::<op>_forward`` / ``<op>_backward``
from a short description: the fakes (meta kernels, for torch.compile and
opcheck), the autograd formula with its ``needs_input_grad`` masking, and a
clear error for second-order gradients, which the kernels do not provide.

The op modules :func:`declare` their ops at import; the loader registers them
once the library is loaded (:func:`register_declared`), since a fake can only
be attached to an op the dispatcher knows.

Every backward schema reads ``(gradients of grad_outputs, the forward's
tensor inputs, its saved_outputs, the forward's non-tensor arguments)`` and
returns the gradients of ``grad_inputs``, in order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.autograd.function import once_differentiable


@dataclass(frozen=True)
class KernelOp:
    name: str  # "cost_volume" for mfdgeo::cost_volume_forward / _backward
    tensor_inputs: int  # the forward's leading tensor arguments; the rest are scalars
    grad_inputs: tuple[int, ...]  # forward arguments the backward returns gradients for
    forward_fake: Callable
    backward_fake: Callable
    grad_outputs: tuple[int, ...] = (0,)  # outputs whose gradients the backward takes
    saved_outputs: tuple[int, ...] = ()  # outputs the backward takes after the inputs


DECLARED: list[KernelOp] = []
_registered: set[str] = set()
_library_loaded = False


def declare(op: KernelOp) -> KernelOp:
    DECLARED.append(op)
    if _library_loaded:
        _register(op)
    return op


def register_declared() -> None:
    """Called by the loader once ``torch.ops.mfdgeo`` exists."""
    global _library_loaded
    _library_loaded = True
    for op in DECLARED:
        _register(op)


def _register(op: KernelOp) -> None:
    if op.name in _registered:
        return
    _registered.add(op.name)
    forward, backward = f"mfdgeo::{op.name}_forward", f"mfdgeo::{op.name}_backward"
    torch.library.register_fake(forward)(op.forward_fake)
    torch.library.register_fake(backward)(op.backward_fake)
    backward_op = getattr(torch.ops.mfdgeo, f"{op.name}_backward")

    def setup_context(ctx, inputs, output):
        _save_for_backward(op, ctx, inputs, output)

    def gradient(ctx, *grads):
        return _gradients(op, backward_op, ctx, grads)

    torch.library.register_autograd(forward, gradient, setup_context=setup_context)
    _register_cuda_kernels(op)

    def no_second_order(ctx, *grads):
        raise NotImplementedError(
            f"mfdgeo.ops.{op.name}: second-order gradients (differentiating the gradient, "
            "e.g. create_graph=True then another backward) are not supported by the C++ "
            "kernel; use backend='reference' for them"
        )

    torch.library.register_autograd(
        backward, no_second_order, setup_context=lambda ctx, inputs, output: None
    )


def _save_for_backward(op: KernelOp, ctx, inputs, output) -> None:
    """What the backward takes after the gradients: the forward's tensor
    inputs and saved outputs, then its non-tensor arguments."""
    outputs = output if isinstance(output, tuple) else (output,)
    ctx.save_for_backward(*inputs[: op.tensor_inputs], *(outputs[i] for i in op.saved_outputs))
    ctx.scalars = inputs[op.tensor_inputs :]


def _gradients(op: KernelOp, backward: Callable, ctx, grads) -> tuple:
    """``backward`` on the saved arguments; its gradients in the forward's
    argument slots, None where no gradient is asked for."""
    grad_outputs = (grads[i].contiguous() for i in op.grad_outputs)
    results = backward(*grad_outputs, *ctx.saved_tensors, *ctx.scalars)
    results = results if isinstance(results, tuple) else (results,)
    masked = [None] * len(ctx.needs_input_grad)
    for index, grad in zip(op.grad_inputs, results, strict=True):
        if ctx.needs_input_grad[index]:
            masked[index] = grad
    return tuple(masked)


def _register_cuda_kernels(op: KernelOp) -> None:
    """The Triton kernels as the CUDA implementation of the op's C++ schemas,
    where a GPU and Triton are present (the C++ kernels are CPU-only)."""
    from . import _triton

    if not (torch.cuda.is_available() and _triton.installed()):
        return
    for name, kernel in _triton.op_module(op.name).CUDA_KERNELS.items():
        torch.library.register_kernel(f"mfdgeo::{name}", "cuda", kernel)


def python_function(op: KernelOp, forward: Callable, backward: Callable):
    """An autograd.Function with the op's registered autograd rule around
    ``forward`` / ``backward``, implementations with the signatures of the C++
    ops (the Triton kernels): inputs and saved outputs kept for the backward,
    integer and bool outputs non-differentiable, gradients masked by
    ``needs_input_grad``; first order only, as the C++ ops."""

    class Function(torch.autograd.Function):
        @staticmethod
        def forward(ctx, *inputs):
            output = forward(*inputs)
            _save_for_backward(op, ctx, inputs, output)
            outputs = output if isinstance(output, tuple) else (output,)
            ctx.mark_non_differentiable(*(o for o in outputs if not o.is_floating_point()))
            return output

        @staticmethod
        @once_differentiable
        def backward(ctx, *grads):
            return _gradients(op, backward, ctx, grads)

    Function.__name__ = Function.__qualname__ = f"{op.name}_function"
    return Function


_triton_functions: dict = {}


def triton_function(op: KernelOp):
    """The autograd.Function of ``op`` on its Triton launchers."""
    if op.name not in _triton_functions:
        from . import _triton

        module = _triton.op_module(op.name)
        _triton_functions[op.name] = python_function(op, module.forward, module.backward)
    return _triton_functions[op.name]


# --- checks shared by the fakes: the kernels' checks, without values ------


def check_same_device(op: str, **tensors: torch.Tensor) -> None:
    """Every tensor on one device: a meta tensor among CPU ones would route the
    call here and return uninitialised memory on the CPU."""
    (first_name, first), *rest = tensors.items()
    for name, tensor in rest:
        torch._check_value(
            tensor.device == first.device,
            lambda name=name, tensor=tensor: (
                f"{op}: argument '{name}' must be on the device of '{first_name}' "
                f"({first.device}), got {tensor.device}"
            ),
        )


def check_shape(op: str, name: str, tensor: torch.Tensor, expected: tuple) -> None:
    """``expected`` holds sizes or None (any size)."""

    def message():
        want = ", ".join("*" if e is None else str(e) for e in expected)
        return f"{op}: argument '{name}' must have shape [{want}], got {list(tensor.shape)}"

    torch._check_value(tensor.dim() == len(expected), message)
    for size, want in zip(tensor.shape, expected, strict=True):
        if want is not None:
            torch._check_value(size == want, message)


def check_dtype(op: str, name: str, tensor: torch.Tensor, dtypes: tuple) -> None:
    torch._check_value(
        tensor.dtype in dtypes,
        lambda: (
            f"{op}: argument '{name}' must have dtype {' or '.join(map(str, dtypes))}, "
            f"got {tensor.dtype}"
        ),
    )
