// Shared geometry and sampling helpers of every mfdgeo kernel.
//
// Conventions (README.md, API): u is the column, v the row, pixel centres at integer
// coordinates (grid_sample's align_corners=True).
//
// A *projection* is a 4x4 row-major double matrix P built in Python
// (mfdgeo/ops/_geometry.py) from K, K_source and T. It maps the homogeneous
// vector [d*u, d*v, d, 1] of target pixel (u, v) at depth d to
//   row 0, 1, 2: p = K_source (R d K^-1 [u, v, 1] + t)   (image-plane point)
//   row 3:       z = (R d K^-1 [u, v, 1] + t)_z          (depth in the source camera)
// Folding K, R, t into one matrix keeps the per-sample work at a few FMAs and
// lets the gradient with respect to K and T flow through torch in Python.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace mfdgeo {

// Added to p_z before the division, as Monodepth2's Project3D does.
constexpr double kProjectionEps = 1e-7;

// One image row of target pixels: p_k(u, d) = d * ray_k(u) + translation_k,
// with ray_k affine in u (ray_k = P[k] . [u, v, 1]).
struct RowRays {
  double ray_offset[4];  // ray_k at u = 0
  double ray_slope[4];   // ray_k increment per unit of u
  double translation[4];

  RowRays(const double* P, double v) {
    for (int k = 0; k < 4; ++k) {
      const double* row = P + 4 * k;
      ray_slope[k] = row[0];
      ray_offset[k] = row[1] * v + row[2];
      translation[k] = row[3];
    }
  }

  double ray(int k, double u) const { return ray_offset[k] + ray_slope[k] * u; }
};

// One image row of target pixels at one depth: every projected quantity is an
// affine function of u along the row, so a row costs one multiply-add per term.
struct RowProjection {
  double offset[4];  // value at u = 0
  double slope[4];   // increment per unit of u

  RowProjection(const RowRays& rays, double depth) {
    for (int k = 0; k < 4; ++k) {
      slope[k] = depth * rays.ray_slope[k];
      offset[k] = depth * rays.ray_offset[k] + rays.translation[k];
    }
  }
};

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
                                 const Window& window, bool require_in_front, int64_t H,
                                 int64_t W, WindowSamples* out) {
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
    const bool ok = ((z > 0.0) | !require_in_front) & (x >= window.x_lo) &
                    (x <= window.x_hi) & (y >= window.y_lo) & (y <= window.y_hi);
    const double xs = ok ? x : 0.0, ys = ok ? y : 0.0;  // keep the int conversion defined
    const int64_t x0 = std::min<int64_t>(static_cast<int64_t>(xs), x_max);
    const int64_t y0 = std::min<int64_t>(static_cast<int64_t>(ys), y_max);
    corner[u] = y0 * W + x0;
    fx[u] = xs - static_cast<double>(x0);
    fy[u] = ys - static_cast<double>(y0);
    valid[u] = ok;
  }
}

// Padding of bilinear sampling, as grid_sample's padding_mode.
enum class Padding { kZeros, kBorder };

// Every target pixel of one row projected at its own depth and sampled with
// padding, computed for the whole row in one vectorisable pass.
//
// Tap k of pixel u (k = 0..3: (x0,y0), (x1,y0), (x0,y1), (x1,y1)) has pixel
// index offset[k][u], weight[k][u] and the derivatives of the weight with
// respect to x and y. Taps outside the image have weight and derivatives 0
// (zeros padding reads 0 there) and the offset of the nearest image pixel, so
// that kernels may read all four taps without a branch. Border padding clamps x, y into the
// image first, and a clamped coordinate, the border itself included, has
// derivative 0: exactly grid_sample's rules (align_corners=True). A NaN
// coordinate reads nothing.
struct PaddedRowSamples {
  std::vector<double> x, y;  // unclamped source-image position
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

template <typename scalar_t>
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
    xs[u] = x;
    ys[u] = y;
    inv_pz[u] = inv;
    ray0[u] = r0;
    ray1[u] = r1;
    ray2[u] = r2;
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
      dwx[k][u] = in[k] ? dxk[k] : 0.0;
      dwy[k][u] = in[k] ? dyk[k] : 0.0;
    }
  }
}

}  // namespace mfdgeo
