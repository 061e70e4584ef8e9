// CPU kernels of photometric_error; the specification is in photometric_error.h.
#include "photometric_error.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "checks.h"
#include "parallel_grain.h"
#include "ssim_window.h"

namespace mfdgeo {
namespace {

constexpr const char* kOp = "photometric_error";

// alpha weighs SSIM against L1; outside [0, 1] the error is no longer a
// convex combination of the two (and may be negative).
void check_alpha(double alpha) {
  TORCH_CHECK_VALUE(alpha >= 0.0 && alpha <= 1.0, kOp, ": argument 'alpha' must be in [0, 1], got ",
                    alpha);  // NaN fails too
}

template <typename scalar_t>
void forward_kernel(const scalar_t* target, const scalar_t* reconstructed, int64_t B, int64_t C,
                    int64_t H, int64_t W, double alpha, scalar_t* error) {
  const scalar_t w_ssim = static_cast<scalar_t>(alpha / C);
  const scalar_t w_l1 = static_cast<scalar_t>((1.0 - alpha) / C);
  const int64_t plane = H * W;
  // Parallel over (b, v) rows; each task sums the channels of its rows in order.
  at::parallel_for(0, B * H, grain_for(W * C), [&](int64_t begin, int64_t end) {
    ssim_window::RowSums<scalar_t> sums;
    std::vector<scalar_t> means, loss(static_cast<size_t>(plane));
    for (int64_t r = begin; r < end;) {
      const int64_t b = r / H, v0 = r % H, v1 = std::min<int64_t>(H, v0 + (end - r));
      scalar_t* out = error + b * plane;
      std::fill(out + v0 * W, out + v1 * W, scalar_t(0));
      for (int64_t c = 0; c < C; ++c) {
        const int64_t offset = (b * C + c) * plane;
        const scalar_t *t = target + offset, *p = reconstructed + offset;
        ssim_window::loss_rows(t, p, H, W, v0, v1, &sums, &means, loss.data());
#pragma omp simd
        for (int64_t i = v0 * W; i < v1 * W; ++i)
          out[i] += w_ssim * loss[i] + w_l1 * std::abs(t[i] - p[i]);
      }
      r += v1 - v0;
    }
  });
}

template <typename scalar_t>
void backward_kernel(const scalar_t* grad, const scalar_t* target, const scalar_t* reconstructed,
                     int64_t B, int64_t C, int64_t H, int64_t W, double alpha,
                     scalar_t* grad_target, scalar_t* grad_reconstructed) {
  const scalar_t w_ssim = static_cast<scalar_t>(alpha / C);
  const scalar_t w_l1 = static_cast<scalar_t>((1.0 - alpha) / C);
  const int64_t plane = H * W;
  // Parallel over (b, c) planes: every plane's gradient is its own.
  at::parallel_for(0, B * C, grain_for(plane), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> grad_ssim(static_cast<size_t>(plane));
    for (int64_t bc = begin; bc < end; ++bc) {
      const scalar_t* g = grad + (bc / C) * plane;
      const scalar_t *t = target + bc * plane, *p = reconstructed + bc * plane;
      scalar_t *gt = grad_target + bc * plane, *gp = grad_reconstructed + bc * plane;
#pragma omp simd
      for (int64_t i = 0; i < plane; ++i) {
        grad_ssim[i] = w_ssim * g[i];
        const scalar_t diff = t[i] - p[i];
        const scalar_t l1 = diff > 0 ? w_l1 * g[i] : (diff < 0 ? -w_l1 * g[i] : scalar_t(0));
        gt[i] = l1;
        gp[i] = -l1;
      }
      ssim_window::backward_plane(t, p, grad_ssim.data(), H, W, gt, gp);
    }
  });
}

}  // namespace

at::Tensor photometric_error_forward_cpu(const at::Tensor& target, const at::Tensor& reconstructed,
                                         double alpha) {
  check_image_pair(kOp, "target", target, "reconstructed", reconstructed);
  check_alpha(alpha);
  const int64_t B = target.size(0), C = target.size(1), H = target.size(2), W = target.size(3);
  at::Tensor error = at::empty({B, 1, H, W}, target.options());
  if (error.numel() == 0) return error;
  check_channels(kOp, "target", target, 1);
  const at::Tensor tc = target.contiguous(), rc = reconstructed.contiguous();
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "photometric_error_forward", [&] {
    forward_kernel<scalar_t>(tc.data_ptr<scalar_t>(), rc.data_ptr<scalar_t>(), B, C, H, W, alpha,
                             error.data_ptr<scalar_t>());
  });
  return error;
}

std::tuple<at::Tensor, at::Tensor> photometric_error_backward_cpu(const at::Tensor& grad_error,
                                                                  const at::Tensor& target,
                                                                  const at::Tensor& reconstructed,
                                                                  double alpha) {
  check_image_pair(kOp, "target", target, "reconstructed", reconstructed);
  check_alpha(alpha);
  const int64_t B = target.size(0), C = target.size(1), H = target.size(2), W = target.size(3);
  check_shape(kOp, "grad_error", grad_error, {B, 1, H, W});
  check_cpu_dtype(kOp, "grad_error", grad_error, target.scalar_type());
  at::Tensor grad_target = at::zeros(target.sizes(), target.options());
  at::Tensor grad_reconstructed = at::zeros(target.sizes(), target.options());
  if (grad_target.numel() == 0) return {grad_target, grad_reconstructed};
  const at::Tensor tc = target.contiguous(), rc = reconstructed.contiguous();
  const at::Tensor gc = grad_error.contiguous();
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "photometric_error_backward", [&] {
    backward_kernel<scalar_t>(
        gc.data_ptr<scalar_t>(), tc.data_ptr<scalar_t>(), rc.data_ptr<scalar_t>(), B, C, H, W,
        alpha, grad_target.data_ptr<scalar_t>(), grad_reconstructed.data_ptr<scalar_t>());
  });
  return {grad_target, grad_reconstructed};
}

// The schemas of photometric_error, written once; the arguments are specified
// in photometric_error.h. Python registers the fake kernels and autograd
// (mfdgeo/ops/_ssim.py).
TORCH_LIBRARY_FRAGMENT(mfdgeo, m) {
  m.def("photometric_error_forward(Tensor target, Tensor reconstructed, float alpha) -> Tensor");
  m.def(
      "photometric_error_backward(Tensor grad_error, Tensor target, Tensor reconstructed, "
      "float alpha) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("photometric_error_forward", &photometric_error_forward_cpu);
  m.impl("photometric_error_backward", &photometric_error_backward_cpu);
}

}  // namespace mfdgeo
