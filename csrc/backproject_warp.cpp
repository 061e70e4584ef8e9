// CPU kernels of backproject_warp; the specification is in backproject_warp.h.
#include "backproject_warp.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <type_traits>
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
  TORCH_CHECK_VALUE(source.dim() == 4, kOp, ": argument 'source' must have shape [B, C, H, W], got ",
                    shape_string(source.sizes()));
  const int64_t B = source.size(0), C = source.size(1), H = source.size(2), W = source.size(3);
  check_shape(kOp, "depth", depth, {B, H, W});
  check_shape(kOp, "projection", projection, {B, 4, 4});
  check_features(kOp, "source", source);
  check_cpu_dtype(kOp, "depth", depth, source.scalar_type());
  check_cpu_dtype(kOp, "projection", projection, at::kDouble);
  return {B, C, H, W, parse_padding(padding)};
}

// Calls body(std::integral_constant<int64_t, K>) with K = C for the channel
// counts of images (1 and 3), so that their channel loops unroll, and K = 0
// (meaning "C at run time") otherwise.
template <typename Body>
void dispatch_channels(int64_t C, const Body& body) {
  if (C == 3) {
    body(std::integral_constant<int64_t, 3>{});
  } else if (C == 1) {
    body(std::integral_constant<int64_t, 1>{});
  } else {
    body(std::integral_constant<int64_t, 0>{});
  }
}

template <typename scalar_t, int64_t kChannels>
void forward_kernel(const Dims& n, const scalar_t* source, const scalar_t* depth,
                    const double* projection, scalar_t* warped, bool* valid) {
  const int64_t C = kChannels ? kChannels : n.C;
  at::parallel_for(0, n.B * n.H, 1, [&](int64_t begin, int64_t end) {
    PaddedRowSamples samples;
    samples.resize(n.W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / n.H, v = r % n.H;
      const RowRays rays(projection + b * 16, static_cast<double>(v));
      sample_row_padded(rays, depth + r * n.W, n.H, n.W, n.padding, &samples);
      const int64_t plane = n.H * n.W;
      const scalar_t* image = source + b * C * plane;
      scalar_t* out = warped + b * C * plane + v * n.W;
      for (int64_t u = 0; u < n.W; ++u) {
        valid[r * n.W + u] = samples.valid[u];
        const int64_t o0 = samples.offset[0][u], o1 = samples.offset[1][u];
        const int64_t o2 = samples.offset[2][u], o3 = samples.offset[3][u];
        const scalar_t w0 = static_cast<scalar_t>(samples.weight[0][u]);
        const scalar_t w1 = static_cast<scalar_t>(samples.weight[1][u]);
        const scalar_t w2 = static_cast<scalar_t>(samples.weight[2][u]);
        const scalar_t w3 = static_cast<scalar_t>(samples.weight[3][u]);
        for (int64_t c = 0; c < C; ++c) {
          const scalar_t* channel = image + c * plane;
          out[c * plane + u] =
              bilinear_blend(w0, channel[o0], w1, channel[o1], w2, channel[o2], w3, channel[o3]);
        }
      }
    }
  });
}

template <typename scalar_t, int64_t kChannels>
void backward_kernel(const Dims& n, const scalar_t* grad_warped, const scalar_t* source,
                     const scalar_t* depth, const double* projection, scalar_t* grad_source,
                     scalar_t* grad_depth, double* grad_projection) {
  const int64_t C = kChannels ? kChannels : n.C;
  const int64_t plane = n.H * n.W, image_numel = C * plane;
  const int64_t parts = scatter_partitions(n.H);
  std::vector<double> partial(static_cast<size_t>(parts * 12));
  for (int64_t b = 0; b < n.B; ++b) {
    const scalar_t* image = source + b * image_numel;
    const scalar_t* grad_out = grad_warped + b * image_numel;
    parallel_scatter_rows(n.H, grad_source + b * image_numel, image_numel,
                          [&](int64_t part, int64_t v_begin, int64_t v_end, scalar_t* grad_image) {
      double grad_p[12] = {};  // d loss / d P[0:3, :], row-major; local: no false sharing
      PaddedRowSamples s;
      s.resize(n.W);
      std::vector<double> grad_xs(n.W), grad_ys(n.W);
      for (int64_t v = v_begin; v < v_end; ++v) {
        const int64_t row = (b * n.H + v) * n.W;
        sample_row_padded(RowRays(projection + b * 16, static_cast<double>(v)), depth + row, n.H,
                          n.W, n.padding, &s);
        // Pass 1, per pixel: scatter into the source taps, and d loss / d (x, y).
        // All four taps, branch-free: a tap outside the image has weight and
        // derivatives 0 and points at an image pixel (geometry.h).
        for (int64_t u = 0; u < n.W; ++u) {
          int64_t offset[4];
          scalar_t w[4], dot[4] = {0, 0, 0, 0};
          for (int k = 0; k < 4; ++k) {
            offset[k] = s.offset[k][u];
            w[k] = static_cast<scalar_t>(s.weight[k][u]);
          }
          for (int64_t c = 0; c < C; ++c) {
            const scalar_t gc = grad_out[c * plane + v * n.W + u];
            const scalar_t* channel = image + c * plane;
            scalar_t* grad_channel = grad_image + c * plane;
            for (int k = 0; k < 4; ++k) {
              grad_channel[offset[k]] = multiply_add(w[k], gc, grad_channel[offset[k]]);
              dot[k] = multiply_add(gc, channel[offset[k]], dot[k]);
            }
          }
          double grad_x = 0.0, grad_y = 0.0;
          for (int k = 0; k < 4; ++k) {
            grad_x += s.dweight_dx[k][u] * dot[k];
            grad_y += s.dweight_dy[k][u] * dot[k];
          }
          grad_xs[u] = grad_x;
          grad_ys[u] = grad_y;
        }
        // Pass 2, vectorised over the row: the chain rule to p, depth and P.
        // x = p0 / (p2 + eps), y = p1 / (p2 + eps). A clamped coordinate has
        // grad 0 and may be infinite: skip its term rather than form 0 * inf.
        const double dv = static_cast<double>(v);
        double sums[12] = {};
#pragma omp simd reduction(+ : sums[:12])
        for (int64_t u = 0; u < n.W; ++u) {
          const double gx = grad_xs[u], gy = grad_ys[u], inv = s.inv_pz[u];
          const double term_x = gx != 0.0 ? gx * s.x[u] : 0.0;
          const double term_y = gy != 0.0 ? gy * s.y[u] : 0.0;
          const double g0 = gx * inv, g1 = gy * inv, g2 = -(term_x + term_y) * inv;
          grad_depth[row + u] =
              static_cast<scalar_t>(g0 * s.ray[0][u] + g1 * s.ray[1][u] + g2 * s.ray[2][u]);
          const double d = static_cast<double>(depth[row + u]);
          const double h0 = d * static_cast<double>(u), h1 = d * dv;  // h = [d u, d v, d, 1]
          sums[0] += g0 * h0;
          sums[1] += g0 * h1;
          sums[2] += g0 * d;
          sums[3] += g0;
          sums[4] += g1 * h0;
          sums[5] += g1 * h1;
          sums[6] += g1 * d;
          sums[7] += g1;
          sums[8] += g2 * h0;
          sums[9] += g2 * h1;
          sums[10] += g2 * d;
          sums[11] += g2;
        }
        for (int i = 0; i < 12; ++i) grad_p[i] += sums[i];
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
  at::Tensor warped = at::empty({n.B, n.C, n.H, n.W}, source.options());
  at::Tensor valid = at::empty({n.B, n.H, n.W}, source.options().dtype(at::kBool));
  if (valid.numel() == 0) return {warped, valid};
  const at::Tensor source_c = source.contiguous(), depth_c = depth.contiguous();
  const at::Tensor proj = projection.contiguous();
  AT_DISPATCH_FLOATING_TYPES(source.scalar_type(), "backproject_warp_forward", [&] {
    dispatch_channels(n.C, [&](auto channels) {
      forward_kernel<scalar_t, decltype(channels)::value>(
          n, source_c.data_ptr<scalar_t>(), depth_c.data_ptr<scalar_t>(), proj.data_ptr<double>(),
          warped.data_ptr<scalar_t>(), valid.data_ptr<bool>());
    });
  });
  return {warped, valid};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> backproject_warp_backward_cpu(
    const at::Tensor& grad_warped, const at::Tensor& source, const at::Tensor& depth,
    const at::Tensor& projection, c10::string_view padding) {
  const Dims n = check_inputs(source, depth, projection, padding);
  check_shape(kOp, "grad_warped", grad_warped, {n.B, n.C, n.H, n.W});
  check_cpu_dtype(kOp, "grad_warped", grad_warped, source.scalar_type());
  at::Tensor grad_source = at::zeros({n.B, n.C, n.H, n.W}, source.options());
  at::Tensor grad_depth = at::empty({n.B, n.H, n.W}, source.options());  // every pixel written
  at::Tensor grad_projection = at::zeros({n.B, 4, 4}, projection.options());
  if (grad_depth.numel() == 0) return {grad_source, grad_depth, grad_projection};
  const at::Tensor grad = grad_warped.contiguous(), source_c = source.contiguous();
  const at::Tensor depth_c = depth.contiguous(), proj = projection.contiguous();
  AT_DISPATCH_FLOATING_TYPES(source.scalar_type(), "backproject_warp_backward", [&] {
    dispatch_channels(n.C, [&](auto channels) {
      backward_kernel<scalar_t, decltype(channels)::value>(
          n, grad.data_ptr<scalar_t>(), source_c.data_ptr<scalar_t>(), depth_c.data_ptr<scalar_t>(),
          proj.data_ptr<double>(), grad_source.data_ptr<scalar_t>(),
          grad_depth.data_ptr<scalar_t>(), grad_projection.data_ptr<double>());
    });
  });
  return {grad_source, grad_depth, grad_projection};
}

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("backproject_warp_forward", &backproject_warp_forward_cpu);
  m.impl("backproject_warp_backward", &backproject_warp_backward_cpu);
}

}  // namespace mfdgeo
