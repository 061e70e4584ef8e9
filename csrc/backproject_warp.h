// backproject_warp: the source image sampled at the projection of every
// target pixel at its own depth (Monodepth2's BackprojectDepth + Project3D +
// grid_sample(align_corners=True)).
//
// Ops mfdgeo::backproject_warp_forward -> (warped, valid) and
// mfdgeo::backproject_warp_backward -> (grad_source, grad_depth,
// grad_projection). Schema: see the TORCH_LIBRARY_FRAGMENT in
// backproject_warp.cpp, beside the CPU kernels declared below.
//
// Arguments (the Python wrapper mfdgeo.ops.backproject_warp builds the depth
// and the projection from the public [B, 1, H, W] depth, K, K_source and T):
//   source      [B, C, H, W]  float32 or float64
//   depth       [B, H, W]     same dtype as source
//   projection  [B, 4, 4]     float64, see projection.h
//   padding     "zeros" or "border"
//   warped      [B, C, H, W]  dtype of source
//   valid       [B, H, W]     bool
//   grad_warped [B, C, H, W]  dtype of source
//   grad_source [B, C, H, W], grad_depth [B, H, W]: dtype of source
//   grad_projection [B, 4, 4] float64 (row 3, the depth row, is never differentiated)
//
// Planar (NCHW), unlike cost_volume: the warp's inputs are images, C = 3,
// where channels-last buys no vector loads and costs transposing copies of
// the source, the warped image and the source gradient on every call. The
// bilinear taps of a row are computed once and read by every channel.
//
// Target pixel (u, v) at depth d = depth[b, v, u] projects to
// p = P[0:3] [d u, d v, d, 1], (x, y) = p_xy / (p_z + 1e-7), z = P[3] [...].
// warped = bilinear(source, x, y) with the padding rules of DESIGN.md
// (sample_row_padded in backproject_warp.cpp), for every pixel, points behind
// the camera included.
// valid = z > 0 and 0 <= x <= W-1 and 0 <= y <= H-1.
// A pixel whose depth is not finite (inf or NaN) has no position: it is
// invalid, reads nothing (warped = 0) and contributes nothing to any gradient
// (its grad_depth is 0), so one such pixel leaves grad_projection finite.
//
// Backward: grad_source is scattered through per-partition buffers summed in
// a fixed order, grad_projection through per-partition sums added in the same
// order, so gradients are deterministic for a given number of threads.
#pragma once

#include <ATen/ATen.h>

#include <string>
#include <tuple>

namespace mfdgeo {

std::tuple<at::Tensor, at::Tensor> backproject_warp_forward_cpu(const at::Tensor& source,
                                                                const at::Tensor& depth,
                                                                const at::Tensor& projection,
                                                                c10::string_view padding);

std::tuple<at::Tensor, at::Tensor, at::Tensor> backproject_warp_backward_cpu(
    const at::Tensor& grad_warped, const at::Tensor& source, const at::Tensor& depth,
    const at::Tensor& projection, c10::string_view padding);

}  // namespace mfdgeo
