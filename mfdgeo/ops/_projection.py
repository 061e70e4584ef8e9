"""Folds intrinsics and poses into the 4x4 projection the C++ kernels take
(csrc/projection.h), and inverts intrinsics. A leaf of mfdgeo.ops."""

from __future__ import annotations

import torch

from ._checks import has_values


def inverse_intrinsics(op: str, K: torch.Tensor) -> torch.Tensor:
    """K^-1 of [..., 3, 3] intrinsics; ValueError for a singular K."""
    K_inv, info = torch.linalg.inv_ex(K)
    if has_values(K) and K.numel() and bool((info != 0).any()):
        raise ValueError(f"{op}: argument 'K' is singular and has no inverse")
    return K_inv


def projection_matrices(op: str, K: torch.Tensor, K_source: torch.Tensor, T: torch.Tensor):
    """[B, S, 4, 4] float64 projection of csrc/projection.h.

    K [B, 3, 3], K_source [B, S, 3, 3], T [B, S, 4, 4]. Row k of the result
    maps [d*u, d*v, d, 1] to p_x, p_y, p_z (k = 0, 1, 2) and to the point's
    depth z in the source camera (k = 3).
    """
    K = K.to(torch.float64)
    K_source = K_source.to(torch.float64)
    T = T.to(torch.float64)
    rotation_by_K_inv = T[..., :3, :3] @ inverse_intrinsics(op, K)[:, None]  # [B, S, 3, 3]
    camera = torch.cat([rotation_by_K_inv, T[..., :3, 3:]], dim=-1)  # [B, S, 3, 4]
    image = K_source @ camera  # [B, S, 3, 4]
    return torch.cat([image, camera[..., 2:3, :]], dim=-2).contiguous()
