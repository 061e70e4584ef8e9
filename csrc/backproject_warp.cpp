// CPU kernels of backproject_warp; the specification is in backproject_warp.h.
#include "backproject_warp.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "arith.h"
#include "checks.h"
#include "geometry.h"
#include "parallel_scatter.h"

namespace mfdgeo {
namespace {

constexpr const char* kOp = "backproject_warp";

struct Dims {
  int64_t B, C, H, W;
  Padding padding;
};

Padding parse_padding(c10::string_view padding) {
  if (padding == "zeros") return Padding::kZeros;
  if (padding == "border") return Padding::kBorder;
  TORCH_CHECK_VALUE(false, kOp, ": argument 'padding' must be \"zeros\" or \"border\", got \"",
                    std::string(padding), "\"");
  return Padding::kZeros;
}

Dims check_inputs(const at::Tensor& source, const at::Tensor& depth, const at::Tensor& projection,
                  c10::string_view padding) {
  TORCH_CHECK_VALUE(source.dim() == 4, kOp,
                    ": argument 'source' must have shape [B, H, W, C] (channels-last), got ",
                    shape_string(source.sizes()));
  const int64_t B = source.size(0), H = source.size(1), W = source.size(2), C = source.size(3);
  check_shape(kOp, "depth", depth, {B, H, W});
  check_shape(kOp, "projection", projection, {B, 4, 4});
  TORCH_CHECK_VALUE(source.scalar_type() == at::kFloat || source.scalar_type() == at::kDouble,
                    kOp, ": argument 'source' must be float32 or float64, got ",
                    source.scalar_type());
  check_cpu_dtype(kOp, "source", source, source.scalar_type());
  check_cpu_dtype(kOp, "depth", depth, source.scalar_type());
  check_cpu_dtype(kOp, "projection", projection, at::kDouble);
  return {B, C, H, W, parse_padding(padding)};
}

template <typename scalar_t>
void forward_kernel(const Dims& n, const scalar_t* source, const scalar_t* depth,
                    const double* projection, scalar_t* warped, bool* valid) {
  at::parallel_for(0, n.B * n.H, 1, [&](int64_t begin, int64_t end) {
    PaddedRowSamples samples;
    samples.resize(n.W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / n.H, v = r % n.H;
      const RowRays rays(projection + b * 16, static_cast<double>(v));
      sample_row_padded(rays, depth + r * n.W, n.H, n.W, n.padding, &samples);
      const scalar_t* image = source + b * n.H * n.W * n.C;
      for (int64_t u = 0; u < n.W; ++u) {
        valid[r * n.W + u] = samples.valid[u];
        const scalar_t* t0 = image + samples.offset[0][u] * n.C;
        const scalar_t* t1 = image + samples.offset[1][u] * n.C;
        const scalar_t* t2 = image + samples.offset[2][u] * n.C;
        const scalar_t* t3 = image + samples.offset[3][u] * n.C;
        const scalar_t w0 = static_cast<scalar_t>(samples.weight[0][u]);
        const scalar_t w1 = static_cast<scalar_t>(samples.weight[1][u]);
        const scalar_t w2 = static_cast<scalar_t>(samples.weight[2][u]);
        const scalar_t w3 = static_cast<scalar_t>(samples.weight[3][u]);
        scalar_t* out = warped + (r * n.W + u) * n.C;
        for (int64_t c = 0; c < n.C; ++c)
          out[c] = bilinear_blend(w0, t0[c], w1, t1[c], w2, t2[c], w3, t3[c]);
      }
    }
  });
}

template <typename scalar_t>
void backward_kernel(const Dims& n, const scalar_t* grad_warped, const scalar_t* source,
                     const scalar_t* depth, const double* projection, scalar_t* grad_source,
                     scalar_t* grad_depth, double* grad_projection) {
  const int64_t image_numel = n.H * n.W * n.C;
  const int64_t parts = scatter_partitions(n.H);
  std::vector<double> partial(static_cast<size_t>(parts * 12));
  for (int64_t b = 0; b < n.B; ++b) {
    const scalar_t* image = source + b * image_numel;
    parallel_scatter_rows(n.H, grad_source + b * image_numel, image_numel,
                          [&](int64_t part, int64_t v_begin, int64_t v_end, scalar_t* grad_image) {
      double grad_p[12] = {};  // d loss / d P[0:3, :], row-major; local: no false sharing
      PaddedRowSamples s;
      s.resize(n.W);
      for (int64_t v = v_begin; v < v_end; ++v) {
        const int64_t row = (b * n.H + v) * n.W;
        sample_row_padded(RowRays(projection + b * 16, static_cast<double>(v)), depth + row, n.H,
                          n.W, n.padding, &s);
        for (int64_t u = 0; u < n.W; ++u) {
          const scalar_t* g = grad_warped + (row + u) * n.C;
          // All four taps, branch-free: a tap outside the image has weight and
          // derivatives 0 and points at an image pixel (geometry.h).
          const scalar_t* tap[4];
          scalar_t* grad_tap[4];
          scalar_t w[4], dot[4] = {0, 0, 0, 0};
          for (int k = 0; k < 4; ++k) {
            tap[k] = image + s.offset[k][u] * n.C;
            grad_tap[k] = grad_image + s.offset[k][u] * n.C;
            w[k] = static_cast<scalar_t>(s.weight[k][u]);
          }
          for (int64_t c = 0; c < n.C; ++c) {
            const scalar_t gc = g[c];
            for (int k = 0; k < 4; ++k) {
              grad_tap[k][c] = multiply_add(w[k], gc, grad_tap[k][c]);
              dot[k] = multiply_add(gc, tap[k][c], dot[k]);
            }
          }
          double grad_x = 0.0, grad_y = 0.0;
          for (int k = 0; k < 4; ++k) {
            grad_x += s.dweight_dx[k][u] * dot[k];
            grad_y += s.dweight_dy[k][u] * dot[k];
          }
          // x = p0 / (p2 + eps), y = p1 / (p2 + eps). A clamped coordinate has
          // grad 0 and may be infinite: skip its term rather than form 0 * inf.
          const double inv = s.inv_pz[u];
          const double term_x = grad_x != 0.0 ? grad_x * s.x[u] : 0.0;
          const double term_y = grad_y != 0.0 ? grad_y * s.y[u] : 0.0;
          const double grad_pk[3] = {grad_x * inv, grad_y * inv, -(term_x + term_y) * inv};
          grad_depth[row + u] = static_cast<scalar_t>(
              grad_pk[0] * s.ray[0][u] + grad_pk[1] * s.ray[1][u] + grad_pk[2] * s.ray[2][u]);
          const double d = depth[row + u];
          const double homogeneous[4] = {d * u, d * v, d, 1.0};
          for (int k = 0; k < 3; ++k)
            for (int j = 0; j < 4; ++j) grad_p[4 * k + j] += grad_pk[k] * homogeneous[j];
        }
      }
      std::copy(grad_p, grad_p + 12, partial.begin() + part * 12);
    });
    double* out = grad_projection + b * 16;
    for (int64_t part = 0; part < parts; ++part)
      for (int i = 0; i < 12; ++i) out[i] += partial[part * 12 + i];
  }
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> backproject_warp_forward_cpu(const at::Tensor& source,
                                                                const at::Tensor& depth,
                                                                const at::Tensor& projection,
                                                                c10::string_view padding) {
  const Dims n = check_inputs(source, depth, projection, padding);
  at::Tensor warped = at::empty({n.B, n.H, n.W, n.C}, source.options());
  at::Tensor valid = at::empty({n.B, n.H, n.W}, source.options().dtype(at::kBool));
  if (valid.numel() == 0) return {warped, valid};
  const at::Tensor source_c = source.contiguous(), depth_c = depth.contiguous();
  const at::Tensor proj = projection.contiguous();
  AT_DISPATCH_FLOATING_TYPES(source.scalar_type(), "backproject_warp_forward", [&] {
    forward_kernel<scalar_t>(n, source_c.data_ptr<scalar_t>(), depth_c.data_ptr<scalar_t>(),
                             proj.data_ptr<double>(), warped.data_ptr<scalar_t>(),
                             valid.data_ptr<bool>());
  });
  return {warped, valid};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> backproject_warp_backward_cpu(
    const at::Tensor& grad_warped, const at::Tensor& source, const at::Tensor& depth,
    const at::Tensor& projection, c10::string_view padding) {
  const Dims n = check_inputs(source, depth, projection, padding);
  check_shape(kOp, "grad_warped", grad_warped, {n.B, n.H, n.W, n.C});
  check_cpu_dtype(kOp, "grad_warped", grad_warped, source.scalar_type());
  at::Tensor grad_source = at::zeros({n.B, n.H, n.W, n.C}, source.options());
  at::Tensor grad_depth = at::zeros({n.B, n.H, n.W}, source.options());
  at::Tensor grad_projection = at::zeros({n.B, 4, 4}, projection.options());
  if (grad_depth.numel() == 0) return {grad_source, grad_depth, grad_projection};
  const at::Tensor grad = grad_warped.contiguous(), source_c = source.contiguous();
  const at::Tensor depth_c = depth.contiguous(), proj = projection.contiguous();
  AT_DISPATCH_FLOATING_TYPES(source.scalar_type(), "backproject_warp_backward", [&] {
    backward_kernel<scalar_t>(n, grad.data_ptr<scalar_t>(), source_c.data_ptr<scalar_t>(),
                              depth_c.data_ptr<scalar_t>(), proj.data_ptr<double>(),
                              grad_source.data_ptr<scalar_t>(), grad_depth.data_ptr<scalar_t>(),
                              grad_projection.data_ptr<double>());
  });
  return {grad_source, grad_depth, grad_projection};
}

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("backproject_warp_forward", &backproject_warp_forward_cpu);
  m.impl("backproject_warp_backward", &backproject_warp_backward_cpu);
}

}  // namespace mfdgeo
