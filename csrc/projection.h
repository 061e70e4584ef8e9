// The projection every mfdgeo warping kernel shares: the convention of the
// `projection` argument and the per-row rays that evaluate it. The samplers
// built on it are each op's own (cost_volume.cpp, backproject_warp.cpp).
//
// Conventions (DESIGN.md, "Conventions shared by every op"): u is the column,
// v the row, pixel centres at integer coordinates (grid_sample's
// align_corners=True).
//
// A *projection* is a 4x4 row-major double matrix P built in Python
// (mfdgeo/ops/_projection.py) from K, K_source and T. It maps the homogeneous
// vector [d*u, d*v, d, 1] of target pixel (u, v) at depth d to
//   row 0, 1, 2: p = K_source (R d K^-1 [u, v, 1] + t)   (image-plane point)
//   row 3:       z = (R d K^-1 [u, v, 1] + t)_z          (depth in the source camera)
// Folding K, R, t into one matrix keeps the per-sample work at a few FMAs and
// lets the gradient with respect to K and T flow through torch in Python.
#pragma once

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

}  // namespace mfdgeo
