// CPU kernels of backproject_warp; the specification is in backproject_warp.h.
#include "backproject_warp.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

#include "arith.h"
#include "checks.h"
#include "parallel_grain.h"
#include "parallel_scatter.h"
#include "projection.h"

namespace mfdgeo {
namespace {

constexpr const char* kOp = "backproject_warp";

// Padding of bilinear sampling, as grid_sample's padding_mode.
enum class Padding { kZeros, kBorder };

// The warp's sampler, unlike the cost volume's window sampler, samples every
// pixel with padding and keeps the weights' derivatives for the backward.
//
// Every target pixel of one row projected at its own depth and sampled with
// padding, computed for the whole row in one vectorisable pass.
//
// Tap k of pixel u (k = 0..3: (x0,y0), (x1,y0), (x0,y1), (x1,y1)) has pixel
// index offset[k][u], weight[k][u] and the derivatives of the weight with
// respect to x and y. Taps outside the image have weight and derivatives 0
// (zeros padding reads 0 there) and the offset of the nearest image pixel, so
// that kernels may read all four taps without a branch. Border padding clamps
// x, y into the image first, and a clamped coordinate, the border itself
// included, has derivative 0: exactly grid_sample's rules (align_corners=True).
// A NaN coordinate reads nothing. A pixel of non-finite depth always has one:
// d * ray_k is inf or NaN, and x = p_0 / (p_2 + eps) is then inf / inf, inf * 0
// or NaN, so it reads nothing and is invalid, as in the reference.
struct PaddedRowSamples {
  std::vector<double> x, y;    // unclamped source-image position
  std::vector<double> inv_pz;  // 1 / (p_z + kProjectionEps), for the chain rule
  std::vector<double> ray[3];  // d p_k / d depth
  std::vector<uint8_t> valid;  // in front of the camera and inside the image
  std::vector<int64_t> offset[4];
  std::vector<double> weight[4], dweight_dx[4], dweight_dy[4];

  void resize(int64_t W) {
    for (auto* v : {&x, &y, &inv_pz, &ray[0], &ray[1], &ray[2]}) v->resize(W);
    valid.resize(W);
    for (int k = 0; k < 4; ++k) {
      offset[k].resize(W);
      weight[k].resize(W);
      dweight_dx[k].resize(W);
      dweight_dy[k].resize(W);
    }
  }
};

// kForBackward: also the positions, rays and the weights' derivatives,
// which the forward does not read (their stores were a third of its time).
template <bool kForBackward, typename scalar_t>
inline void sample_row_padded(const RowRays& rays, const scalar_t* depth, int64_t H, int64_t W,
                              Padding padding, PaddedRowSamples* out) {
  const double x_max = static_cast<double>(W - 1), y_max = static_cast<double>(H - 1);
  const bool border = padding == Padding::kBorder;
  // Zeros padding: points beyond one pixel outside read nothing; bounding
  // them there keeps the int conversion defined.
  const double lo_x = border ? 0.0 : -2.0, hi_x = border ? x_max : x_max + 2.0;
  const double lo_y = border ? 0.0 : -2.0, hi_y = border ? y_max : y_max + 2.0;
  double* xs = out->x.data();
  double* ys = out->y.data();
  double* inv_pz = out->inv_pz.data();
  double *ray0 = out->ray[0].data(), *ray1 = out->ray[1].data(), *ray2 = out->ray[2].data();
  uint8_t* valid = out->valid.data();
  int64_t* off[4];
  double *w[4], *dwx[4], *dwy[4];
  for (int k = 0; k < 4; ++k) {
    off[k] = out->offset[k].data();
    w[k] = out->weight[k].data();
    dwx[k] = out->dweight_dx[k].data();
    dwy[k] = out->dweight_dy[k].data();
  }
#pragma omp simd
  for (int64_t u = 0; u < W; ++u) {
    const double uu = static_cast<double>(u), d = static_cast<double>(depth[u]);
    const double r0 = rays.ray(0, uu), r1 = rays.ray(1, uu), r2 = rays.ray(2, uu);
    const double inv = 1.0 / (d * r2 + rays.translation[2] + kProjectionEps);
    const double x = (d * r0 + rays.translation[0]) * inv;
    const double y = (d * r1 + rays.translation[1]) * inv;
    const double z = d * rays.ray(3, uu) + rays.translation[3];
    if constexpr (kForBackward) {
      xs[u] = x;
      ys[u] = y;
      inv_pz[u] = inv;
      ray0[u] = r0;
      ray1[u] = r1;
      ray2[u] = r2;
    }
    valid[u] = (z > 0.0) & (x >= 0.0) & (x <= x_max) & (y >= 0.0) & (y <= y_max);
    const bool defined = (x == x) & (y == y);
    // Strictly inside the clamping range: the coordinate keeps its derivative.
    const bool free_x = (x > lo_x) & (x < hi_x), free_y = (y > lo_y) & (y < hi_y);
    const double xc = free_x ? x : (x >= hi_x ? hi_x : lo_x);  // NaN -> lo (read nothing below)
    const double yc = free_y ? y : (y >= hi_y ? hi_y : lo_y);
    const double gx = (border & !free_x) ? 0.0 : 1.0, gy = (border & !free_y) ? 0.0 : 1.0;
    const double fx = std::floor(xc), fy = std::floor(yc);
    const int64_t x0 = static_cast<int64_t>(fx), y0 = static_cast<int64_t>(fy);
    const double wx1 = xc - fx, wy1 = yc - fy, wx0 = 1.0 - wx1, wy0 = 1.0 - wy1;
    const bool in_x0 = (x0 >= 0) & (x0 < W), in_x1 = (x0 + 1 >= 0) & (x0 + 1 < W);
    const bool in_y0 = (y0 >= 0) & (y0 < H), in_y1 = (y0 + 1 >= 0) & (y0 + 1 < H);
    const bool in[4] = {defined & in_x0 & in_y0, defined & in_x1 & in_y0, defined & in_x0 & in_y1,
                        defined & in_x1 & in_y1};
    const int64_t xa = std::min<int64_t>(std::max<int64_t>(x0, 0), W - 1);
    const int64_t xb = std::min<int64_t>(std::max<int64_t>(x0 + 1, 0), W - 1);
    const int64_t ya = std::min<int64_t>(std::max<int64_t>(y0, 0), H - 1) * W;
    const int64_t yb = std::min<int64_t>(std::max<int64_t>(y0 + 1, 0), H - 1) * W;
    const int64_t idx[4] = {ya + xa, ya + xb, yb + xa, yb + xb};
    const double wk[4] = {wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1};
    const double dxk[4] = {-wy0 * gx, wy0 * gx, -wy1 * gx, wy1 * gx};
    const double dyk[4] = {-wx0 * gy, -wx1 * gy, wx0 * gy, wx1 * gy};
    for (int k = 0; k < 4; ++k) {
      off[k][u] = idx[k];
      w[k][u] = in[k] ? wk[k] : 0.0;
      if constexpr (kForBackward) {
        dwx[k][u] = in[k] ? dxk[k] : 0.0;
        dwy[k][u] = in[k] ? dyk[k] : 0.0;
      }
    }
  }
}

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
  check_rank(kOp, "source", source, 4, "[B, C, H, W]");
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
  at::parallel_for(0, n.B * n.H, grain_for(n.W * C), [&](int64_t begin, int64_t end) {
    PaddedRowSamples samples;
    samples.resize(n.W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / n.H, v = r % n.H;
      const RowRays rays(projection + b * 16, static_cast<double>(v));
      sample_row_padded<false>(rays, depth + r * n.W, n.H, n.W, n.padding, &samples);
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
  const int64_t parts = scatter_partitions(n.H, n.W * C);
  std::vector<double> partial(static_cast<size_t>(parts * 12));
  for (int64_t b = 0; b < n.B; ++b) {
    const scalar_t* image = source + b * image_numel;
    const scalar_t* grad_out = grad_warped + b * image_numel;
    parallel_scatter_rows(n.H, n.W * C, grad_source + b * image_numel, image_numel,
                          [&](int64_t part, int64_t v_begin, int64_t v_end, scalar_t* grad_image) {
      double grad_p[12] = {};  // d loss / d P[0:3, :], row-major; local: no false sharing
      PaddedRowSamples s;
      s.resize(n.W);
      std::vector<double> grad_xs(n.W), grad_ys(n.W);
      for (int64_t v = v_begin; v < v_end; ++v) {
        const int64_t row = (b * n.H + v) * n.W;
        sample_row_padded<true>(RowRays(projection + b * 16, static_cast<double>(v)), depth + row,
                                n.H, n.W, n.padding, &s);
        // Pass 1, per pixel: scatter into the source taps, and d loss / d (x, y).
        // All four taps, branch-free: a tap outside the image has weight and
        // derivatives 0 and points at an image pixel (sample_row_padded).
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
        // A pixel of non-finite depth reads nothing (gx = gy = 0), but its
        // 1 / (p2 + eps) and h = [d u, d v, d, 1] may be inf or NaN: both stand
        // in as 0, so that it adds exactly 0 to grad_depth and grad_projection
        // (0 * inf would make the whole sample's grad_projection NaN).
        const double dv = static_cast<double>(v);
        double sums[12] = {};
#pragma omp simd reduction(+ : sums[:12])
        for (int64_t u = 0; u < n.W; ++u) {
          const double depth_u = static_cast<double>(depth[row + u]);
          const bool finite = depth_u - depth_u == 0.0;
          const double d = finite ? depth_u : 0.0, inv = finite ? s.inv_pz[u] : 0.0;
          const double gx = grad_xs[u], gy = grad_ys[u];
          const double term_x = gx != 0.0 ? gx * s.x[u] : 0.0;
          const double term_y = gy != 0.0 ? gy * s.y[u] : 0.0;
          const double g0 = gx * inv, g1 = gy * inv, g2 = -(term_x + term_y) * inv;
          grad_depth[row + u] =
              static_cast<scalar_t>(g0 * s.ray[0][u] + g1 * s.ray[1][u] + g2 * s.ray[2][u]);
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

// The schemas of backproject_warp, written once; the arguments are specified
// in backproject_warp.h. Python registers the fake kernels and autograd
// (mfdgeo/ops/_backproject_warp.py).
TORCH_LIBRARY_FRAGMENT(mfdgeo, m) {
  m.def(
      "backproject_warp_forward(Tensor source, Tensor depth, Tensor projection, str padding) "
      "-> (Tensor, Tensor)");
  m.def(
      "backproject_warp_backward(Tensor grad_warped, Tensor source, Tensor depth, "
      "Tensor projection, str padding) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("backproject_warp_forward", &backproject_warp_forward_cpu);
  m.impl("backproject_warp_backward", &backproject_warp_backward_cpu);
}

}  // namespace mfdgeo
