"""Input validation shared by the public ops and their references.

Every failure is a ``ValueError`` that names the op, the argument, the
expected shape and the shape it got.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

KERNEL_DTYPES = (torch.float32, torch.float64)


def shape_str(shape: Sequence[int | str]) -> str:
    return "[" + ", ".join(str(s) for s in shape) + "]"


def fail_shape(op: str, name: str, expected: str, tensor: torch.Tensor) -> None:
    raise ValueError(
        f"{op}: argument '{name}' must have shape {expected}, got {shape_str(tensor.shape)}"
    )


def require_tensor(op: str, name: str, value) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise ValueError(
            f"{op}: argument '{name}' must be a torch.Tensor, got {type(value).__name__}"
        )
    if not value.is_floating_point():
        raise ValueError(
            f"{op}: argument '{name}' must be a floating-point tensor, got {value.dtype}"
        )
    return value


def require_like(op: str, name: str, value: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    """`value` must share dtype and device with `ref` (the features)."""
    if value.dtype != ref.dtype:
        raise ValueError(
            f"{op}: argument '{name}' must have the dtype of '{ref_name}' ({ref.dtype}), "
            f"got {value.dtype}"
        )
    require_device(op, name, value, ref_name, ref)


def require_device(
    op: str, name: str, value: torch.Tensor, ref_name: str, ref: torch.Tensor
) -> None:
    if value.device != ref.device:
        raise ValueError(
            f"{op}: argument '{name}' must be on the device of '{ref_name}' ({ref.device}), "
            f"got {value.device}"
        )


def intrinsics(op: str, name: str, K, batch: int, ref: torch.Tensor) -> torch.Tensor:
    """[B, 3, 3] from a 3x3 or 4x4 matrix, batched ([B, ...]) or shared by the batch."""
    K = require_tensor(op, name, K)
    require_device(op, name, K, "target", ref)
    if K.dim() == 2 and K.shape[0] == K.shape[1] and K.shape[0] in (3, 4):
        K = K.expand(batch, *K.shape)
    if K.dim() != 3 or K.shape[0] != batch or K.shape[1] != K.shape[2] or K.shape[1] not in (3, 4):
        fail_shape(op, name, f"[{batch}, 3, 3] or [{batch}, 4, 4] (or [3, 3] / [4, 4])", K)
    return K[:, :3, :3]


def source_intrinsics(op: str, K_source, K: torch.Tensor, views: int, ref) -> torch.Tensor:
    """[B, S, 3, 3]: one matrix per source view, shared ones broadcast; K when None."""
    batch = K.shape[0]
    if K_source is None:
        return K[:, None].expand(batch, views, 3, 3)
    K_source = require_tensor(op, "K_source", K_source)
    require_device(op, "K_source", K_source, "target", ref)
    if K_source.dim() == 4:
        if (
            K_source.shape[:2] != (batch, views)
            or K_source.shape[2] != K_source.shape[3]
            or K_source.shape[2] not in (3, 4)
        ):
            fail_shape(
                op, "K_source", f"[{batch}, {views}, 3, 3] or [{batch}, {views}, 4, 4]", K_source
            )
        return K_source[:, :, :3, :3]
    return intrinsics(op, "K_source", K_source, batch, ref)[:, None].expand(batch, views, 3, 3)


def poses(
    op: str, name: str, T, batch: int, views: int, ref, allow_unstacked: bool
) -> torch.Tensor:
    """[B, S, 4, 4]; a [B, 4, 4] tensor is accepted when S == 1 and `allow_unstacked`."""
    T = require_tensor(op, name, T)
    require_device(op, name, T, "target", ref)
    if allow_unstacked and T.dim() == 3 and views == 1:
        T = T[:, None]
    if T.dim() != 4 or tuple(T.shape) != (batch, views, 4, 4):
        fail_shape(op, name, f"[{batch}, {views}, 4, 4]", T)
    return T


def require_positive(op: str, name: str, values: torch.Tensor) -> None:
    """Data-dependent, so skipped while torch.compile traces (shapes are still checked)."""
    if torch.compiler.is_compiling():
        return
    if values.numel() and not bool(torch.isfinite(values).all() and (values > 0).all()):
        bad = values[~(torch.isfinite(values) & (values > 0))][0].item()
        raise ValueError(f"{op}: argument '{name}' must be positive and finite, got a value {bad}")
