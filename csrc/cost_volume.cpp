// CPU kernels of cost_volume; the specification is in cost_volume.h.
#include "cost_volume.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <vector>

#include "arith.h"
#include "checks.h"
#include "geometry.h"
#include "parallel_scatter.h"

namespace mfdgeo {
namespace {

constexpr const char* kOp = "cost_volume";

struct Dims {
  int64_t B, S, C, H, W, D, border;
  bool manydepth;  // ManyDepth's matching rules (cost_volume.h)
  int64_t image_numel() const { return H * W * C; }
  // cost = sum / divisor(count): max(count, 1), or ManyDepth's count + 1e-7.
  template <typename scalar_t>
  scalar_t divisor(int32_t count) const {
    return manydepth ? static_cast<scalar_t>(count) + static_cast<scalar_t>(1e-7)
                     : static_cast<scalar_t>(std::max<int32_t>(count, 1));
  }
};

Dims check_inputs(const at::Tensor& target, const at::Tensor& sources,
                  const at::Tensor& projection, const at::Tensor& depth_bins, int64_t border,
                  bool manydepth) {
  TORCH_CHECK_VALUE(target.dim() == 4, kOp,
                    ": argument 'target' must have shape [B, H, W, C] (channels-last), got ",
                    shape_string(target.sizes()));
  const int64_t B = target.size(0), H = target.size(1), W = target.size(2), C = target.size(3);
  TORCH_CHECK_VALUE(sources.dim() == 5, kOp,
                    ": argument 'sources' must have shape [B, S, H, W, C] (channels-last), got ",
                    shape_string(sources.sizes()));
  const int64_t S = sources.size(1);
  check_shape(kOp, "sources", sources, {B, S, H, W, C});
  check_shape(kOp, "projection", projection, {B, S, 4, 4});
  TORCH_CHECK_VALUE(depth_bins.dim() == 2, kOp,
                    ": argument 'depth_bins' must have shape [B, D], got ",
                    shape_string(depth_bins.sizes()));
  const int64_t D = depth_bins.size(1);
  check_shape(kOp, "depth_bins", depth_bins, {B, D});
  check_features(kOp, "target", target);
  check_cpu_dtype(kOp, "sources", sources, target.scalar_type());
  check_cpu_dtype(kOp, "projection", projection, at::kDouble);
  check_cpu_dtype(kOp, "depth_bins", depth_bins, at::kDouble);
  TORCH_CHECK_VALUE(border >= 0, kOp, ": argument 'border' must be >= 0, got ", border);
  TORCH_CHECK_VALUE(C >= 1, kOp, ": argument 'target' must have at least one channel, got shape ",
                    shape_string(target.sizes()));
  return {B, S, C, H, W, D, border, manydepth};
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
  sample_row_in_window(row, n.border, n.W - n.border, Window{lo, x_hi, lo, y_hi}, !n.manydepth,
                       n.H, n.W, samples);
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
  const scalar_t wa = taps.weight[0], wb = taps.weight[1], wc = taps.weight[2],
                 wd = taps.weight[3];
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
                    const double* projection, const double* bins, scalar_t* cost,
                    int32_t* count) {
  const int64_t u_begin = n.border, u_end = n.W - n.border;  // target columns [u_begin, u_end)
  // One task per (b, d, v) row: parallel over bins and rows, not only batch.
  at::parallel_for(0, n.B * n.D * n.H, 1, [&](int64_t begin, int64_t end) {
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
  const scalar_t wa = taps.weight[0], wb = taps.weight[1], wc = taps.weight[2],
                 wd = taps.weight[3];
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
    parallel_scatter_rows(n.H, grad_sources + b * batch_numel, batch_numel,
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
              const scalar_t g = grad_row[u] / n.divisor<scalar_t>(count_row[u]) /
                                 static_cast<scalar_t>(n.C);
              bilinear_l1_backward(g, target_row + u * n.C, Taps<scalar_t>(samples, u, image, n.C),
                                   n.C, grad_target_row + u * n.C, grad_image,
                                   signed_grad.data());
            }
          }
        }
      }
    });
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

std::tuple<at::Tensor, at::Tensor> cost_volume_backward_cpu(
    const at::Tensor& grad_cost, const at::Tensor& target, const at::Tensor& sources,
    const at::Tensor& projection, const at::Tensor& depth_bins, const at::Tensor& count,
    int64_t border, bool manydepth) {
  const Dims n = check_inputs(target, sources, projection, depth_bins, border, manydepth);
  check_shape(kOp, "grad_cost", grad_cost, {n.B, n.D, n.H, n.W});
  check_cpu_dtype(kOp, "grad_cost", grad_cost, target.scalar_type());
  check_shape(kOp, "count", count, {n.B, n.D, n.H, n.W});
  check_cpu_dtype(kOp, "count", count, at::kInt);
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

TORCH_LIBRARY_IMPL(mfdgeo, CPU, m) {
  m.impl("cost_volume_forward", &cost_volume_forward_cpu);
  m.impl("cost_volume_backward", &cost_volume_backward_cpu);
}

}  // namespace mfdgeo
