// CPU kernels of ssim; the specification is in ssim.h.
#include "ssim.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "checks.h"
#include "parallel_grain.h"
#include "ssim_window.h"

namespace mfdgeo {

namespace {

constexpr const char* kOp = "ssim";

template <typename scalar_t>
void forward_kernel(const scalar_t* x, const scalar_t* y, int64_t planes, int64_t H, int64_t W,
                    scalar_t* loss) {
  at::parallel_for(0, planes * H, grain_for(W), [&](int64_t begin, int64_t end) {
    ssim_window::RowSums<scalar_t> sums;
    std::vector<scalar_t> means;
    for (int64_t r = begin; r < end;) {
      const int64_t plane = r / H, v0 = r % H, v1 = std::min<int64_t>(H, v0 + (end - r));
      const int64_t offset = plane * H * W;
      ssim_window::loss_rows(x + offset, y + offset, H, W, v0, v1, &sums, &means, loss + offset);
      r += v1 - v0;
    }
  });
}

// Parallel over planes: every plane's gradient is its own.
template <typename scalar_t>
void backward_kernel(const scalar_t* grad, const scalar_t* x, const scalar_t* y, int64_t planes,
                     int64_t H, int64_t W, scalar_t* grad_x, scalar_t* grad_y) {
  const int64_t plane = H * W;
  at::parallel_for(0, planes, grain_for(plane), [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p)
      ssim_window::backward_plane(x + p * plane, y + p * plane, grad + p * plane, H, W,
                                  grad_x + p * plane, grad_y + p * plane);
  });
}

}  // namespace

at::Tensor ssim_forward_cpu(const at::Tensor& x, const at::Tensor& y) {
  check_image_pair(kOp, "x", x, "y", y);
  at::Tensor loss = at::empty(x.sizes(), x.options());
  if (loss.numel() == 0) return loss;
  const at::Tensor xc = x.contiguous(), yc = y.contiguous();
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssim_forward", [&] {
    forward_kernel<scalar_t>(xc.data_ptr<scalar_t>(), yc.data_ptr<scalar_t>(),
                             x.size(0) * x.size(1), x.size(2), x.size(3),
                             loss.data_ptr<scalar_t>());
  });
  return loss;
}

std::tuple<at::Tensor, at::Tensor> ssim_backward_cpu(const at::Tensor& grad_loss,
                                                     const at::Tensor& x, const at::Tensor& y) {
  check_image_pair(kOp, "x", x, "y", y);
  check_shape(kOp, "grad_loss", grad_loss, {x.size(0), x.size(1), x.size(2), x.size(3)});
  check_cpu_dtype(kOp, "grad_loss", grad_loss, x.scalar_type());
  at::Tensor grad_x = at::zeros(x.sizes(), x.options());
  at::Tensor grad_y = at::zeros(x.sizes(), x.options());
  if (grad_x.numel() == 0) return {grad_x, grad_y};
  const at::Tensor xc = x.contiguous(), yc = y.contiguous(), gc = grad_loss.contiguous();
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssim_backward", [&] {
    backward_kernel<scalar_t>(gc.data_ptr<scalar_t>(), xc.data_ptr<scalar_t>(),
                              yc.data_ptr<scalar_t>(), x.size(0) * x.size(1), x.size(2), x.size(3),
                              grad_x.data_ptr<scalar_t>(), grad_y.data_ptr<scalar_t>());
  });
  return {grad_x, grad_y};
}

// The schemas of ssim, written once; the arguments are specified in ssim.h.
// Python registers the fake kernels and autograd (mfdgeo/ops/_ssim.py).
TORCH_LIBRARY_FRAGMENT(mfdgeo, m) {
  m.def("ssim_forward(Tensor x, Tensor y) -> Tensor");
  m.def("ssim_backward(Tensor grad_loss, Tensor x, Tensor y) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("ssim_forward", &ssim_forward_cpu);
  m.impl("ssim_backward", &ssim_backward_cpu);
}

}  // namespace mfdgeo
