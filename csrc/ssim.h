// ssim: Monodepth2's SSIM loss map of two images.
//
// Ops mfdgeo::ssim_forward(x, y) -> loss and mfdgeo::ssim_backward ->
// (grad_x, grad_y). Schema: see the TORCH_LIBRARY_FRAGMENT in ssim.cpp,
// beside the CPU kernels declared below.
//
// Arguments:
//   x, y        [B, C, H, W]  float32 or float64, H >= 2 and W >= 2
//   loss        [B, C, H, W]  clamp((1 - SSIM) / 2, 0, 1)
//   grad_loss, grad_x, grad_y  [B, C, H, W], dtype of x
//
// SSIM = (2 mx my + C1)(2 sxy + C2) / ((mx^2 + my^2 + C1)(sx + sy + C2)) with
// mx, my, sx = E[x^2] - mx^2, sy, sxy = E[xy] - mx my taken over the 3x3
// window of a reflection-padded image, C1 = 0.01^2, C2 = 0.03^2 (Monodepth2's
// SSIM module). The gradient of the clamp is autograd's: it passes where
// 0 <= (1 - SSIM) / 2 <= 1. The shared machinery is in ssim_window.h.
//
// Forward is parallel over image rows, backward over (b, c) planes; neither
// has a race or an atomic, so both are deterministic.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace mfdgeo {

at::Tensor ssim_forward_cpu(const at::Tensor& x, const at::Tensor& y);

std::tuple<at::Tensor, at::Tensor> ssim_backward_cpu(const at::Tensor& grad_loss,
                                                     const at::Tensor& x, const at::Tensor& y);

}  // namespace mfdgeo
