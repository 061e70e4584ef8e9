"""The cost volume's memory-lean path for devices without a kernel (CUDA, MPS,
...): the reference, run over chunks of depth bins.

The plain reference keeps every bin's warped features for its backward:
[B, C, D, H, W] per source view, about 4.5 GB at B = 12, C = 128, 48 x 160,
D = 96. Bins are independent, so forward computes the volume chunk by chunk
without saving anything but the inputs, and backward recomputes each chunk
under autograd and back-propagates it at once: the peak is one chunk's
graph, not the whole volume's. Values and gradients are the reference's,
the geometry's (K, T, the bins) included.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from . import reference

CHUNK_BINS = 8  # bins per chunk: 1/12 of the reference's saved features at D = 96


def _chunks(num_bins: int, chunk_bins: int):
    return [(lo, min(lo + chunk_bins, num_bins)) for lo in range(0, num_bins, chunk_bins)]


def _volume(target, sources, K, K_source, T, bins, border, rules, chunk_bins):
    B, D = bins.shape
    H, W = target.shape[-2:]
    cost = target.new_empty(B, D, H, W)
    count = torch.empty(B, D, H, W, dtype=torch.int32, device=target.device)
    for lo, hi in _chunks(D, chunk_bins):
        part = reference.cost_volume_validated(
            target, sources, K, K_source, T, bins[:, lo:hi], border, rules
        )
        cost[:, lo:hi], count[:, lo:hi] = part
    return cost, count


class ChunkedCostVolume(torch.autograd.Function):
    """(target, sources, K, K_source, T, bins) -> (cost, count) on the
    validated arguments of ``_checks.cost_volume_args``, differentiable in
    each of the six; the gradients of the inputs that do not require one are
    not computed."""

    @staticmethod
    def forward(ctx, target, sources, K, K_source, T, bins, border, rules, chunk_bins):
        with torch.no_grad():
            cost, count = _volume(target, sources, K, K_source, T, bins, border, rules, chunk_bins)
        ctx.save_for_backward(target, sources, K, K_source, T, bins)
        ctx.options = (border, rules, chunk_bins)
        ctx.mark_non_differentiable(count)
        return cost, count

    @staticmethod
    @once_differentiable  # a second derivative would need the chunks' graphs kept
    def backward(ctx, grad_cost, _grad_count):
        saved = ctx.saved_tensors
        border, rules, chunk_bins = ctx.options
        wants = ctx.needs_input_grad[:6]
        grads = [torch.zeros_like(x) if w else None for x, w in zip(saved, wants, strict=True)]
        inputs = [x.detach().requires_grad_(w) for x, w in zip(saved, wants, strict=True)]
        target, sources, K, K_source, T, bins = inputs
        for lo, hi in _chunks(bins.shape[1], chunk_bins):
            with torch.enable_grad():
                chunk = bins[:, lo:hi]  # a view: its gradient lands in bins' rows lo:hi
                cost, _ = reference.cost_volume_validated(
                    target, sources, K, K_source, T, chunk, border, rules
                )
            differentiable = [x for x, w in zip(inputs, wants, strict=True) if w]
            parts = iter(torch.autograd.grad(cost, differentiable, grad_cost[:, lo:hi]))
            for i, w in enumerate(wants):
                if w:
                    grads[i] += next(parts)
        return (*grads, None, None, None)


def cost_volume_chunked(target, sources, K, K_source, T, bins, border, rules, chunk_bins=None):
    """The reference's (cost, count), computed ``chunk_bins`` bins at a time."""
    chunk_bins = CHUNK_BINS if chunk_bins is None else chunk_bins
    if not isinstance(chunk_bins, int) or chunk_bins < 1:
        raise ValueError(
            f"cost_volume: argument 'chunk_bins' must be an int >= 1, got {chunk_bins!r}"
        )
    return ChunkedCostVolume.apply(target, sources, K, K_source, T, bins, border, rules, chunk_bins)
