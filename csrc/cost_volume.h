// cost_volume: plane-sweep L1 matching cost of target features against source
// features warped over a set of depth hypotheses.
//
// Ops mfdgeo::cost_volume_forward -> (cost, count),
// mfdgeo::cost_volume_backward -> (grad_target, grad_sources) and
// mfdgeo::cost_volume_geometry_backward -> (grad_projection [B, S, 4, 4],
// grad_depth_bins [B, D]), both float64: the gradient with respect to the
// geometry, asked for only when K, T or the bins require one (row 3 of
// grad_projection, the source depth that selects valid samples, is 0; at a
// sample on a pixel's edge the cell the forward samples is differentiated).
// It sums each (b, d, v) row's part in a fixed order: deterministic for any
// number of threads. Schema: see the
// TORCH_LIBRARY_FRAGMENT in cost_volume.cpp, beside the CPU kernels declared
// below.
//
// Arguments (the Python wrapper mfdgeo.ops.cost_volume builds them from the
// public [B, C, H, W] / [B, S, C, H, W] features, K, K_source and T):
//   target      [B, H, W, C]     float32 or float64, channels-last, so that the
//                                bilinear gather of C channels reads contiguous
//                                memory (the backward reuses the saved copy)
//   sources     [B, S, H, W, C]  same dtype as target, channels-last
//   projection  [B, S, 4, 4]     float64, see projection.h (K, K_source, T folded)
//   depth_bins  [B, D]           float64, positive
//   border      int in [0, 2^31 - 1]
//   manydepth   bool, ManyDepth's matching rules (below)
//   grad_cost   [B, D, H, W]     same dtype as target
//   count       [B, D, H, W]     int32, the forward's count, values in [0, S]
//
// For bin i, source s and target pixel (u, v), the pixel is projected at depth
// depth_bins[b, i] to (x, y). The match is valid when the point is in front of
// the source camera, border <= x <= W-1-border, border <= y <= H-1-border, and
// border <= u <= W-1-border, border <= v <= H-1-border. Then
//   e_s   = mean_c |target[b, v, u, c] - bilinear(sources[b, s, :, :, c], x, y)|
//   count = sum_s valid_s                      (int32)
//   cost  = sum_s valid_s * e_s / max(count, 1)
// d|x|/dx is taken as sign(x), 0 at 0, as autograd does.
//
// manydepth = true follows ManyDepth's match_features instead:
//   - a sample is valid when border <= x <= W-border, border <= y <= H-border
//     (one pixel further than above), with no behind-camera test; the target
//     pixel rule is unchanged;
//   - a view whose projection is all zeros (ManyDepth's all-zero pose: no
//     lookup frame) is skipped;
//   - a valid view counts only where e_s > 0;
//   - cost = sum_s counted_s * e_s / (count + 1e-7), in the features' dtype.
//
// grad_target [B, H, W, C] and grad_sources [B, S, H, W, C] come back
// channels-last too.
//
// What the raw backward trusts: that count and border are the forward's, for
// the same target, sources, projection, depth_bins and manydepth (the autograd
// function in Python saves them so). It does not recompute count: it checks
// only that count's values lie in [0, S], so that the divisor, max(count, 1)
// or count + 1e-7, is never 0; any other count gives finite but wrong
// gradients.
//
// Memory: the warped features are never stored: forward writes only the
// [B, D, H, W] outputs; backward recomputes the samples and adds one
// source-sized scatter buffer per extra partition.
// Backward is deterministic for a given number of threads: the scatter into
// grad_sources goes to per-partition buffers that are summed in a fixed order.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace mfdgeo {

std::tuple<at::Tensor, at::Tensor> cost_volume_forward_cpu(const at::Tensor& target,
                                                           const at::Tensor& sources,
                                                           const at::Tensor& projection,
                                                           const at::Tensor& depth_bins,
                                                           int64_t border, bool manydepth);

std::tuple<at::Tensor, at::Tensor> cost_volume_backward_cpu(
    const at::Tensor& grad_cost, const at::Tensor& target, const at::Tensor& sources,
    const at::Tensor& projection, const at::Tensor& depth_bins, const at::Tensor& count,
    int64_t border, bool manydepth);

std::tuple<at::Tensor, at::Tensor> cost_volume_geometry_backward_cpu(
    const at::Tensor& grad_cost, const at::Tensor& target, const at::Tensor& sources,
    const at::Tensor& projection, const at::Tensor& depth_bins, const at::Tensor& count,
    int64_t border, bool manydepth);

}  // namespace mfdgeo
