// photometric_error: the reprojection error of Monodepth2 / ManyDepth,
// alpha * mean_c ssim(target, reconstructed) + (1 - alpha) * mean_c |target - reconstructed|,
// fused: one pass over the channels per pixel, no [B, C, H, W] intermediate.
//
// Ops mfdgeo::photometric_error_forward -> error and
// mfdgeo::photometric_error_backward -> (grad_target, grad_reconstructed).
// Schema: see the TORCH_LIBRARY_FRAGMENT in photometric_error.cpp, beside the
// CPU kernels declared below.
//
// Arguments:
//   target, reconstructed  [B, C, H, W]  float32 or float64, H >= 2 and W >= 2
//   alpha                  float in [0, 1] (NaN rejected)
//   error, grad_error      [B, 1, H, W]  dtype of target
//   grad_target, grad_reconstructed  [B, C, H, W]
//
// ssim is the loss map of ssim.h (ssim_window.h); d|x|/dx is sign(x), 0 at 0.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace mfdgeo {

at::Tensor photometric_error_forward_cpu(const at::Tensor& target, const at::Tensor& reconstructed,
                                         double alpha);

std::tuple<at::Tensor, at::Tensor> photometric_error_backward_cpu(const at::Tensor& grad_error,
                                                                  const at::Tensor& target,
                                                                  const at::Tensor& reconstructed,
                                                                  double alpha);

}  // namespace mfdgeo
