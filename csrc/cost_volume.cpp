// CPU kernels of cost_volume; the specification is in cost_volume.h.
#include "cost_volume.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "arith.h"
#include "checks.h"
#include "parallel_grain.h"
#include "parallel_scatter.h"
#include "projection.h"

namespace mfdgeo {
namespace {

constexpr const char* kOp = "cost_volume";

struct Dims {
  int64_t B, S, C, H, W, D, border;
  bool manydepth;  // ManyDepth's matching rules (cost_volume.h)
  int64_t image_numel() const { return H * W * C; }
  // cost = sum / divisor(count): max(count, 1), or ManyDepth's count + 1e-7;
  // never 0 for the counts the backward accepts (check_count_range).
  template <typename scalar_t>
  scalar_t divisor(int32_t count) const {
    return manydepth ? static_cast<scalar_t>(count) + static_cast<scalar_t>(1e-7)
                     : static_cast<scalar_t>(std::max<int32_t>(count, 1));
  }
};

Dims check_inputs(const at::Tensor& target, const at::Tensor& sources, const at::Tensor& projection,
                  const at::Tensor& depth_bins, int64_t border, bool manydepth) {
  check_rank(kOp, "target", target, 4, "[B, H, W, C] (channels-last)");
  const int64_t B = target.size(0), H = target.size(1), W = target.size(2), C = target.size(3);
  check_rank(kOp, "sources", sources, 5, "[B, S, H, W, C] (channels-last)");
  const int64_t S = sources.size(1);
  check_shape(kOp, "sources", sources, {B, S, H, W, C});
  check_shape(kOp, "projection", projection, {B, S, 4, 4});
  check_rank(kOp, "depth_bins", depth_bins, 2, "[B, D]");
  const int64_t D = depth_bins.size(1);
  check_shape(kOp, "depth_bins", depth_bins, {B, D});
  check_features(kOp, "target", target);
  check_cpu_dtype(kOp, "sources", sources, target.scalar_type());
  check_cpu_dtype(kOp, "projection", projection, at::kDouble);
  check_cpu_dtype(kOp, "depth_bins", depth_bins, at::kDouble);
  // The index arithmetic is int64 (W - 1 - border, ...); a border beyond int32
  // would make it overflow for no use, since border >= (W + 1) / 2 already
  // leaves no valid pixel.
  TORCH_CHECK_VALUE(border >= 0 && border <= std::numeric_limits<int32_t>::max(), kOp,
                    ": argument 'border' must be in [0, 2^31 - 1], got ", border);
  check_channels(kOp, "target", target, 3);
  return {B, S, C, H, W, D, border, manydepth};
}

// The window sampler of the matching rules; the warp has its own (padded)
// sampler, since it samples every pixel and needs the weights' derivatives.
//
// The samples of one target row that land inside a window of the source image,
// computed for the whole row in one vectorisable pass (the per-sample scalar
// work otherwise costs as much as the channel loop). Window bounds must lie in
// [0, W-1] x [0, H-1]. The cell's corner is clamped to (W-2, H-2), so all four
// taps lie inside the image and need no bounds check (x = W-1 reads tap x1
// with weight 1); a one-pixel-wide or -tall image has step 0 on that axis.
// `require_in_front` adds the behind-camera test (source depth z > 0);
// ManyDepth's matching rules have none.
// The taps are corner, corner + step_x, corner + step_y and
// corner + step_x + step_y.
struct WindowSamples {
  std::vector<int64_t> corner;  // y0 * W + x0
  std::vector<double> fx, fy;   // x - x0, y - y0: the weights of taps x1 and y1
  std::vector<uint8_t> valid;   // in front of the camera and inside the window
  int64_t step_x = 1, step_y = 1;

  void resize(int64_t W) {
    corner.resize(W);
    fx.resize(W);
    fy.resize(W);
    valid.resize(W);
  }

  // Weights of the four taps (x0,y0), (x1,y0), (x0,y1), (x1,y1) of sample u.
  void weights(int64_t u, double w[4]) const {
    const double gx = 1.0 - fx[u], gy = 1.0 - fy[u];
    w[0] = gx * gy;
    w[1] = fx[u] * gy;
    w[2] = gx * fy[u];
    w[3] = fx[u] * fy[u];
  }
};

struct Window {
  double x_lo, x_hi, y_lo, y_hi;
};

inline void sample_row_in_window(const RowProjection& row, int64_t u_begin, int64_t u_end,
                                 const Window& window, bool require_in_front, int64_t H, int64_t W,
                                 WindowSamples* out) {
  out->step_x = W > 1 ? 1 : 0;
  out->step_y = H > 1 ? W : 0;
  const int64_t x_max = std::max<int64_t>(W - 2, 0), y_max = std::max<int64_t>(H - 2, 0);
  int64_t* corner = out->corner.data();
  double* fx = out->fx.data();
  double* fy = out->fy.data();
  uint8_t* valid = out->valid.data();
#pragma omp simd
  for (int64_t u = u_begin; u < u_end; ++u) {
    const double uu = static_cast<double>(u);
    const double pz = row.offset[2] + row.slope[2] * uu;
    const double z = row.offset[3] + row.slope[3] * uu;
    const double inv = 1.0 / (pz + kProjectionEps);
    const double x = (row.offset[0] + row.slope[0] * uu) * inv;
    const double y = (row.offset[1] + row.slope[1] * uu) * inv;
    // NaN compares false, so NaN positions are invalid.
    const bool ok = ((z > 0.0) | !require_in_front) & (x >= window.x_lo) & (x <= window.x_hi) &
                    (y >= window.y_lo) & (y <= window.y_hi);
    const double xs = ok ? x : 0.0, ys = ok ? y : 0.0;  // keep the int conversion defined
    const int64_t x0 = std::min<int64_t>(static_cast<int64_t>(xs), x_max);
    const int64_t y0 = std::min<int64_t>(static_cast<int64_t>(ys), y_max);
    corner[u] = y0 * W + x0;
    fx[u] = xs - static_cast<double>(x0);
    fy[u] = ys - static_cast<double>(y0);
    valid[u] = ok;
  }
}

// The backward trusts count to be the forward's (cost_volume.h); a count from
// elsewhere must at least be a possible one, so that no divisor is 0 or
// negative. One pass over count, small beside the backward.
void check_count_range(const at::Tensor& count, int64_t S) {
  if (count.numel() == 0) return;
  const auto [lo, hi] = at::aminmax(count);
  const int64_t min = lo.item<int64_t>(), max = hi.item<int64_t>();
  TORCH_CHECK_VALUE(min >= 0 && max <= S, kOp,
                    ": argument 'count' must hold values in [0, S] = [0, ", S,
                    "] (the forward's count), got values in [", min, ", ", max, "]");
}

inline bool target_row_inside(int64_t v, const Dims& n) {
  return v >= n.border && v <= n.H - 1 - n.border;
}

// The valid-match rule of cost_volume.h for the target columns
// [border, W - border) of one row. Forward and backward share it, so they
// agree on every sample. ManyDepth's window reaches one pixel further
// (x <= W - border) and has no behind-camera test.
inline void match_row(const RowProjection& row, const Dims& n, WindowSamples* samples) {
  const int64_t reach = n.manydepth ? 0 : 1;
  const double lo = static_cast<double>(n.border);
  const double x_hi = static_cast<double>(std::min(n.W - reach - n.border, n.W - 1));
  const double y_hi = static_cast<double>(std::min(n.H - reach - n.border, n.H - 1));
  sample_row_in_window(row, n.border, n.W - n.border, Window{lo, x_hi, lo, y_hi}, !n.manydepth, n.H,
                       n.W, samples);
}

// ManyDepth skips a lookup frame whose pose is all zeros (no frame: the
// zero-cost-volume augmentation); its projection is then all zeros too.
inline bool skipped_view(const Dims& n, const double* projection) {
  if (!n.manydepth) return false;
  for (int k = 0; k < 16; ++k)
    if (projection[k] != 0.0) return false;
  return true;
}

// The four taps of sample u of a row: pointers into a channels-last image and
// the bilinear weights.
template <typename scalar_t>
struct Taps {
  const scalar_t* pixel[4];
  scalar_t weight[4];
  int64_t offset[4];  // in elements, for the scatter of the backward pass

  Taps(const WindowSamples& s, int64_t u, const scalar_t* image, int64_t C) {
    const int64_t base = s.corner[u] * C, dx = s.step_x * C, dy = s.step_y * C;
    const int64_t offsets[4] = {base, base + dx, base + dy, base + dx + dy};
    double w[4];
    s.weights(u, w);
    for (int k = 0; k < 4; ++k) {
      offset[k] = offsets[k];
      pixel[k] = image + offsets[k];
      weight[k] = static_cast<scalar_t>(w[k]);
    }
  }
};

// mean_c |t[c] - sum_k w_k tap_k[c]|, the four taps gathered as the sum runs.
// The channel sum is kept in one vector of lanes and reduced as a tree at the
// end (reduce_lanes): the in-order reduction of `omp simd reduction` costs as
// much as the channel loop itself.
template <typename scalar_t>
inline scalar_t bilinear_l1(const scalar_t* t, const Taps<scalar_t>& taps, int64_t C) {
  constexpr int kLanes = 64 / sizeof(scalar_t);  // one 512-bit vector
  const scalar_t *a = taps.pixel[0], *b = taps.pixel[1], *c = taps.pixel[2], *d = taps.pixel[3];
  const scalar_t wa = taps.weight[0], wb = taps.weight[1], wc = taps.weight[2], wd = taps.weight[3];
  scalar_t lanes[kLanes] = {};
  int64_t ch = 0;
  for (; ch + kLanes <= C; ch += kLanes) {
#pragma omp simd
    for (int l = 0; l < kLanes; ++l) {
      const int64_t i = ch + l;
      lanes[l] += std::abs(t[i] - bilinear_blend(wa, a[i], wb, b[i], wc, c[i], wd, d[i]));
    }
  }
  scalar_t tail = 0;
  for (; ch < C; ++ch)
    tail += std::abs(t[ch] - bilinear_blend(wa, a[ch], wb, b[ch], wc, c[ch], wd, d[ch]));
  return (reduce_lanes<scalar_t, kLanes>(lanes) + tail) / static_cast<scalar_t>(C);
}

template <typename scalar_t>
void forward_kernel(const Dims& n, const scalar_t* target, const scalar_t* sources,
                    const double* projection, const double* bins, scalar_t* cost, int32_t* count) {
  const int64_t u_begin = n.border, u_end = n.W - n.border;  // target columns [u_begin, u_end)
  // One task per (b, d, v) row: parallel over bins and rows, not only batch.
  at::parallel_for(0, n.B * n.D * n.H, grain_for(n.W * n.C * n.S), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> row_sum(n.W);
    std::vector<int32_t> row_count(n.W);
    WindowSamples samples;
    samples.resize(n.W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t v = r % n.H, d = (r / n.H) % n.D, b = r / (n.H * n.D);
      if (!target_row_inside(v, n) || u_begin >= u_end) continue;  // outputs stay zero
      std::fill(row_sum.begin(), row_sum.end(), scalar_t(0));
      std::fill(row_count.begin(), row_count.end(), 0);
      const double depth = bins[b * n.D + d];
      const scalar_t* target_row = target + (b * n.H + v) * n.W * n.C;
      for (int64_t s = 0; s < n.S; ++s) {
        const double* view_projection = projection + (b * n.S + s) * 16;
        if (skipped_view(n, view_projection)) continue;
        const scalar_t* image = sources + (b * n.S + s) * n.image_numel();
        const RowRays rays(view_projection, static_cast<double>(v));
        match_row(RowProjection(rays, depth), n, &samples);
        for (int64_t u = u_begin; u < u_end; ++u) {
          if (!samples.valid[u]) continue;
          const scalar_t e =
              bilinear_l1(target_row + u * n.C, Taps<scalar_t>(samples, u, image, n.C), n.C);
          // ManyDepth counts a view only where its error is non-zero.
          if (n.manydepth && !(e > scalar_t(0))) continue;
          row_sum[u] += e;
          row_count[u] += 1;
        }
      }
      scalar_t* cost_row = cost + r * n.W;
      int32_t* count_row = count + r * n.W;
      for (int64_t u = u_begin; u < u_end; ++u) {
        count_row[u] = row_count[u];
        cost_row[u] = row_sum[u] / n.divisor<scalar_t>(row_count[u]);
      }
    }
  });
}

// Adds the gradient of one sample, g * d(mean_c |t - I|) with g already
// divided by count and C, into the target pixel and, through the bilinear
// weights, into the four taps of grad_image.
template <typename scalar_t>
inline void bilinear_l1_backward(scalar_t g, const scalar_t* t, const Taps<scalar_t>& taps,
                                 int64_t C, scalar_t* grad_t, scalar_t* grad_image,
                                 scalar_t* signed_grad) {
  const scalar_t *a = taps.pixel[0], *b = taps.pixel[1], *c = taps.pixel[2], *d = taps.pixel[3];
  const scalar_t wa = taps.weight[0], wb = taps.weight[1], wc = taps.weight[2], wd = taps.weight[3];
#pragma omp simd
  for (int64_t ch = 0; ch < C; ++ch) {
    const scalar_t diff = t[ch] - bilinear_blend(wa, a[ch], wb, b[ch], wc, c[ch], wd, d[ch]);
    const scalar_t sg = diff > 0 ? g : (diff < 0 ? -g : scalar_t(0));
    signed_grad[ch] = sg;
    grad_t[ch] += sg;
  }
  // Taps share a pixel in one-pixel-wide images, so each tap is its own
  // loop: its stores never alias the loads of the same loop.
  for (int k = 0; k < 4; ++k) {
    const scalar_t w = taps.weight[k];
    if (w == 0) continue;
    scalar_t* out = grad_image + taps.offset[k];
#pragma omp simd
    for (int64_t ch = 0; ch < C; ++ch) out[ch] = multiply_add(-w, signed_grad[ch], out[ch]);
  }
}

template <typename scalar_t>
void backward_kernel(const Dims& n, const scalar_t* grad_cost, const scalar_t* target,
                     const scalar_t* sources, const double* projection, const double* bins,
                     const int32_t* count, scalar_t* grad_target, scalar_t* grad_sources) {
  const int64_t u_begin = n.border, u_end = n.W - n.border;
  const int64_t batch_numel = n.S * n.image_numel();
  for (int64_t b = 0; b < n.B; ++b) {
    // Rows of the target are partitioned; grad_target rows belong to exactly
    // one partition, the scatter into the sources goes through buffers.
    parallel_scatter_rows(n.H, n.D * n.W * n.C * n.S, grad_sources + b * batch_numel, batch_numel,
                          [&](int64_t, int64_t v_begin, int64_t v_end, scalar_t* grad_images) {
      std::vector<scalar_t> signed_grad(n.C);
      WindowSamples samples;
      samples.resize(n.W);
      for (int64_t v = v_begin; v < v_end; ++v) {
        if (!target_row_inside(v, n) || u_begin >= u_end) continue;
        const scalar_t* target_row = target + (b * n.H + v) * n.W * n.C;
        scalar_t* grad_target_row = grad_target + (b * n.H + v) * n.W * n.C;
        for (int64_t d = 0; d < n.D; ++d) {
          const int64_t r = (b * n.D + d) * n.H + v;
          const scalar_t* grad_row = grad_cost + r * n.W;
          const int32_t* count_row = count + r * n.W;
          const double depth = bins[b * n.D + d];
          for (int64_t s = 0; s < n.S; ++s) {
            const double* view_projection = projection + (b * n.S + s) * 16;
            if (skipped_view(n, view_projection)) continue;
            const scalar_t* image = sources + (b * n.S + s) * n.image_numel();
            scalar_t* grad_image = grad_images + s * n.image_numel();
            const RowRays rays(view_projection, static_cast<double>(v));
            match_row(RowProjection(rays, depth), n, &samples);
            for (int64_t u = u_begin; u < u_end; ++u) {
              if (!samples.valid[u] || grad_row[u] == scalar_t(0)) continue;
              // cost = sum_s e_s / divisor(count) and e_s = mean_c |.|. A
              // ManyDepth view left uncounted (e_s = 0) has all-zero signs,
              // so it adds nothing here either.
              const scalar_t g =
                  grad_row[u] / n.divisor<scalar_t>(count_row[u]) / static_cast<scalar_t>(n.C);
              bilinear_l1_backward(g, target_row + u * n.C, Taps<scalar_t>(samples, u, image, n.C),
                                   n.C, grad_target_row + u * n.C, grad_image, signed_grad.data());
            }
          }
        }
      }
    });
  }
}

// The gradient of one valid sample with respect to its position (x, y):
// d(mean_c |t - I(x, y)|)/dx and /dy, from the bilinear weights' derivatives
// (the cell's taps; a one-pixel-wide or -tall axis has equal taps: 0). The
// channel sums are kept in lanes and reduced as a tree (bilinear_l1's
// scheme), in the features' dtype, as the features' own gradient is.
template <typename scalar_t>
inline void bilinear_l1_position_grad(const scalar_t* t, const Taps<scalar_t>& taps, double fx,
                                      double fy, int64_t C, double* d_dx, double* d_dy) {
  constexpr int kLanes = 64 / sizeof(scalar_t);  // one 512-bit vector
  const scalar_t *a = taps.pixel[0], *b = taps.pixel[1], *c = taps.pixel[2], *d = taps.pixel[3];
  const scalar_t wa = taps.weight[0], wb = taps.weight[1], wc = taps.weight[2], wd = taps.weight[3];
  const scalar_t gx = static_cast<scalar_t>(fx), gy = static_cast<scalar_t>(fy);
  const scalar_t hx = static_cast<scalar_t>(1.0 - fx), hy = static_cast<scalar_t>(1.0 - fy);
  // d|t - I|/dI: -1 where t > I, 1 where t < I, 0 at 0 (as autograd takes it).
  const auto sign = [](scalar_t diff) {
    return diff > 0 ? scalar_t(-1) : (diff < 0 ? scalar_t(1) : scalar_t(0));
  };
  scalar_t lanes_x[kLanes] = {}, lanes_y[kLanes] = {};
  int64_t ch = 0;
  for (; ch + kLanes <= C; ch += kLanes) {
#pragma omp simd
    for (int l = 0; l < kLanes; ++l) {
      const int64_t i = ch + l;
      const scalar_t s = sign(t[i] - bilinear_blend(wa, a[i], wb, b[i], wc, c[i], wd, d[i]));
      lanes_x[l] += s * (hy * (b[i] - a[i]) + gy * (d[i] - c[i]));
      lanes_y[l] += s * (hx * (c[i] - a[i]) + gx * (d[i] - b[i]));
    }
  }
  scalar_t tail_x = 0, tail_y = 0;
  for (; ch < C; ++ch) {
    const scalar_t s = sign(t[ch] - bilinear_blend(wa, a[ch], wb, b[ch], wc, c[ch], wd, d[ch]));
    tail_x += s * (hy * (b[ch] - a[ch]) + gy * (d[ch] - c[ch]));
    tail_y += s * (hx * (c[ch] - a[ch]) + gx * (d[ch] - b[ch]));
  }
  *d_dx = static_cast<double>(reduce_lanes<scalar_t, kLanes>(lanes_x) + tail_x) /
          static_cast<double>(C);
  *d_dy = static_cast<double>(reduce_lanes<scalar_t, kLanes>(lanes_y) + tail_y) /
          static_cast<double>(C);
}

// The gradient with respect to the projection's rows 0-2 (row 3, the source
// depth, only selects valid samples) and the bins. Each (b, d, v) row's
// contributions go into its own slot of a buffer, summed in a fixed order
// afterwards: deterministic for any number of threads.
template <typename scalar_t>
void geometry_backward_kernel(const Dims& n, const scalar_t* grad_cost, const scalar_t* target,
                              const scalar_t* sources, const double* projection, const double* bins,
                              const int32_t* count, double* grad_projection, double* grad_bins) {
  const int64_t u_begin = n.border, u_end = n.W - n.border;
  const int64_t rows = n.B * n.D * n.H, per_row = n.S * 12;
  std::vector<double> row_projection(rows * per_row, 0.0), row_bins(rows, 0.0);
  at::parallel_for(0, rows, grain_for(n.W * n.C * n.S), [&](int64_t begin, int64_t end) {
    WindowSamples samples;
    samples.resize(n.W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t v = r % n.H, d = (r / n.H) % n.D, b = r / (n.H * n.D);
      if (!target_row_inside(v, n) || u_begin >= u_end) continue;
      const double depth = bins[b * n.D + d];
      const scalar_t* target_row = target + (b * n.H + v) * n.W * n.C;
      const scalar_t* grad_row = grad_cost + r * n.W;
      const int32_t* count_row = count + r * n.W;
      for (int64_t s = 0; s < n.S; ++s) {
        const double* view_projection = projection + (b * n.S + s) * 16;
        if (skipped_view(n, view_projection)) continue;
        const scalar_t* image = sources + (b * n.S + s) * n.image_numel();
        const RowRays rays(view_projection, static_cast<double>(v));
        const RowProjection row(rays, depth);
        match_row(row, n, &samples);
        double* out = row_projection.data() + r * per_row + s * 12;
        for (int64_t u = u_begin; u < u_end; ++u) {
          if (!samples.valid[u] || grad_row[u] == scalar_t(0)) continue;
          double d_dx, d_dy;
          bilinear_l1_position_grad(target_row + u * n.C, Taps<scalar_t>(samples, u, image, n.C),
                                    samples.fx[u], samples.fy[u], n.C, &d_dx, &d_dy);
          const double g = static_cast<double>(grad_row[u]) /
                           static_cast<double>(n.divisor<scalar_t>(count_row[u]));
          const double uu = static_cast<double>(u);
          const double px = row.offset[0] + row.slope[0] * uu;
          const double py = row.offset[1] + row.slope[1] * uu;
          const double inv = 1.0 / (row.offset[2] + row.slope[2] * uu + kProjectionEps);
          // x = p_x / (p_z + eps), y = p_y / (p_z + eps).
          const double g_px = g * d_dx * inv, g_py = g * d_dy * inv;
          const double g_pz = -(g_px * px + g_py * py) * inv;
          const double point[4] = {depth * uu, depth * static_cast<double>(v), depth, 1.0};
          for (int j = 0; j < 4; ++j) {
            out[j] += g_px * point[j];
            out[4 + j] += g_py * point[j];
            out[8 + j] += g_pz * point[j];
          }
          // p_k = depth * ray_k(u) + translation_k.
          row_bins[r] += g_px * rays.ray(0, uu) + g_py * rays.ray(1, uu) + g_pz * rays.ray(2, uu);
        }
      }
    }
  });
  for (int64_t r = 0; r < rows; ++r) {  // the fixed-order sums
    const int64_t d = (r / n.H) % n.D, b = r / (n.H * n.D);
    grad_bins[b * n.D + d] += row_bins[r];
    for (int64_t s = 0; s < n.S; ++s)
      for (int k = 0; k < 12; ++k)
        grad_projection[(b * n.S + s) * 16 + k] += row_projection[r * per_row + s * 12 + k];
  }
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> cost_volume_forward_cpu(const at::Tensor& target,
                                                           const at::Tensor& sources,
                                                           const at::Tensor& projection,
                                                           const at::Tensor& depth_bins,
                                                           int64_t border, bool manydepth) {
  const Dims n = check_inputs(target, sources, projection, depth_bins, border, manydepth);
  at::Tensor cost = at::zeros({n.B, n.D, n.H, n.W}, target.options());
  at::Tensor count = at::zeros({n.B, n.D, n.H, n.W}, target.options().dtype(at::kInt));
  if (cost.numel() == 0) return {cost, count};
  const at::Tensor target_c = target.contiguous(), sources_c = sources.contiguous();
  const at::Tensor proj = projection.contiguous(), bins = depth_bins.contiguous();
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "cost_volume_forward", [&] {
    forward_kernel<scalar_t>(n, target_c.data_ptr<scalar_t>(), sources_c.data_ptr<scalar_t>(),
                             proj.data_ptr<double>(), bins.data_ptr<double>(),
                             cost.data_ptr<scalar_t>(), count.data_ptr<int32_t>());
  });
  return {cost, count};
}

namespace {

// The arguments both backward ops take: the forward's, its count and grad_cost.
Dims check_backward_inputs(const at::Tensor& grad_cost, const at::Tensor& target,
                           const at::Tensor& sources, const at::Tensor& projection,
                           const at::Tensor& depth_bins, const at::Tensor& count, int64_t border,
                           bool manydepth) {
  const Dims n = check_inputs(target, sources, projection, depth_bins, border, manydepth);
  check_shape(kOp, "grad_cost", grad_cost, {n.B, n.D, n.H, n.W});
  check_cpu_dtype(kOp, "grad_cost", grad_cost, target.scalar_type());
  check_shape(kOp, "count", count, {n.B, n.D, n.H, n.W});
  check_cpu_dtype(kOp, "count", count, at::kInt);
  check_count_range(count, n.S);
  return n;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> cost_volume_backward_cpu(
    const at::Tensor& grad_cost, const at::Tensor& target, const at::Tensor& sources,
    const at::Tensor& projection, const at::Tensor& depth_bins, const at::Tensor& count,
    int64_t border, bool manydepth) {
  const Dims n = check_backward_inputs(grad_cost, target, sources, projection, depth_bins, count,
                                       border, manydepth);
  at::Tensor grad_target = at::zeros({n.B, n.H, n.W, n.C}, target.options());
  at::Tensor grad_sources = at::zeros({n.B, n.S, n.H, n.W, n.C}, target.options());
  if (grad_cost.numel() == 0 || grad_sources.numel() == 0) return {grad_target, grad_sources};
  const at::Tensor target_c = target.contiguous(), sources_c = sources.contiguous();
  const at::Tensor grad = grad_cost.contiguous(), counts = count.contiguous();
  const at::Tensor proj = projection.contiguous(), bins = depth_bins.contiguous();
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "cost_volume_backward", [&] {
    backward_kernel<scalar_t>(n, grad.data_ptr<scalar_t>(), target_c.data_ptr<scalar_t>(),
                              sources_c.data_ptr<scalar_t>(), proj.data_ptr<double>(),
                              bins.data_ptr<double>(), counts.data_ptr<int32_t>(),
                              grad_target.data_ptr<scalar_t>(), grad_sources.data_ptr<scalar_t>());
  });
  return {grad_target, grad_sources};
}

std::tuple<at::Tensor, at::Tensor> cost_volume_geometry_backward_cpu(
    const at::Tensor& grad_cost, const at::Tensor& target, const at::Tensor& sources,
    const at::Tensor& projection, const at::Tensor& depth_bins, const at::Tensor& count,
    int64_t border, bool manydepth) {
  const Dims n = check_backward_inputs(grad_cost, target, sources, projection, depth_bins, count,
                                       border, manydepth);
  at::Tensor grad_projection = at::zeros({n.B, n.S, 4, 4}, projection.options());
  at::Tensor grad_bins = at::zeros({n.B, n.D}, depth_bins.options());
  if (grad_cost.numel() == 0) return {grad_projection, grad_bins};
  const at::Tensor target_c = target.contiguous(), sources_c = sources.contiguous();
  const at::Tensor grad = grad_cost.contiguous(), counts = count.contiguous();
  const at::Tensor proj = projection.contiguous(), bins = depth_bins.contiguous();
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "cost_volume_geometry_backward", [&] {
    geometry_backward_kernel<scalar_t>(
        n, grad.data_ptr<scalar_t>(), target_c.data_ptr<scalar_t>(), sources_c.data_ptr<scalar_t>(),
        proj.data_ptr<double>(), bins.data_ptr<double>(), counts.data_ptr<int32_t>(),
        grad_projection.data_ptr<double>(), grad_bins.data_ptr<double>());
  });
  return {grad_projection, grad_bins};
}

// The schemas of cost_volume, written once; the arguments are specified in
// cost_volume.h. Python registers the fake kernels and autograd
// (mfdgeo/ops/_cost_volume.py).
TORCH_LIBRARY_FRAGMENT(mfdgeo, m) {
  m.def(
      "cost_volume_forward(Tensor target, Tensor sources, Tensor projection, "
      "Tensor depth_bins, int border, bool manydepth=False) -> (Tensor, Tensor)");
  m.def(
      "cost_volume_backward(Tensor grad_cost, Tensor target, Tensor sources, "
      "Tensor projection, Tensor depth_bins, Tensor count, int border, bool manydepth=False) "
      "-> (Tensor, Tensor)");
  m.def(
      "cost_volume_geometry_backward(Tensor grad_cost, Tensor target, Tensor sources, "
      "Tensor projection, Tensor depth_bins, Tensor count, int border, bool manydepth=False) "
      "-> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("cost_volume_forward", &cost_volume_forward_cpu);
  m.impl("cost_volume_backward", &cost_volume_backward_cpu);
  m.impl("cost_volume_geometry_backward", &cost_volume_geometry_backward_cpu);
}

}  // namespace mfdgeo
