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
#include <cstdint>
#include <vector>

namespace mfdgeo {

// Added to p_z before the division, as Monodepth2's Project3D does.
constexpr double kProjectionEps = 1e-7;

// One image row of target pixels at one depth: every projected quantity is an
// affine function of u along the row, so a row costs one multiply-add per term.
struct RowProjection {
  double offset[4];  // value at u = 0
  double slope[4];   // increment per unit of u

  RowProjection(const double* P, double v, double depth) {
    for (int k = 0; k < 4; ++k) {
      const double* row = P + 4 * k;
      slope[k] = depth * row[0];
      offset[k] = depth * (row[1] * v + row[2]) + row[3];
    }
  }
};

// The samples of one target row that land inside a window of the source image,
// computed for the whole row in one vectorisable pass (the per-sample scalar
// work otherwise costs as much as the channel loop). Window bounds must lie in
// [0, W-1] x [0, H-1]. The cell's corner is clamped to (W-2, H-2), so all four
// taps lie inside the image and need no bounds check (x = W-1 reads tap x1
// with weight 1); a one-pixel-wide or -tall image has step 0 on that axis.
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
                                 const Window& window, int64_t H, int64_t W,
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
    const bool ok = (z > 0.0) & (x >= window.x_lo) & (x <= window.x_hi) & (y >= window.y_lo) &
                    (y <= window.y_hi);
    const double xs = ok ? x : 0.0, ys = ok ? y : 0.0;  // keep the int conversion defined
    const int64_t x0 = std::min<int64_t>(static_cast<int64_t>(xs), x_max);
    const int64_t y0 = std::min<int64_t>(static_cast<int64_t>(ys), y_max);
    corner[u] = y0 * W + x0;
    fx[u] = xs - static_cast<double>(x0);
    fy[u] = ys - static_cast<double>(y0);
    valid[u] = ok;
  }
}

}  // namespace mfdgeo
