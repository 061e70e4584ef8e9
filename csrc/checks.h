// Input checks shared by the kernels. The Python wrappers in mfdgeo/ops check
// first and give the friendlier message; these guard direct calls through
// torch.ops.mfdgeo.* so that no input can read out of bounds. Each raises
// Python's ValueError naming the op, the argument, and expected vs actual.
#pragma once

#include <ATen/ATen.h>

#include <sstream>
#include <string>
#include <vector>

namespace mfdgeo {

inline std::string shape_string(at::IntArrayRef sizes) {
  std::ostringstream out;
  out << "[";
  for (size_t i = 0; i < sizes.size(); ++i) out << (i ? ", " : "") << sizes[i];
  out << "]";
  return out.str();
}

// The rank check that comes before the sizes can be named: `layout` is the
// shape in words, e.g. "[B, C, H, W]"; check_shape then checks the sizes.
inline void check_rank(const char* op, const char* name, const at::Tensor& t, int64_t rank,
                       const char* layout) {
  TORCH_CHECK_VALUE(t.dim() == rank, op, ": argument '", name, "' must have shape ", layout,
                    ", got ", shape_string(t.sizes()));
}

// Ops that average over channels divide by C: dimension `dim` of t must be >= 1.
inline void check_channels(const char* op, const char* name, const at::Tensor& t, int64_t dim) {
  TORCH_CHECK_VALUE(t.size(dim) >= 1, op, ": argument '", name,
                    "' must have at least one channel, got shape ", shape_string(t.sizes()));
}

// `expected` uses -1 for "any size".
inline void check_shape(const char* op, const char* name, const at::Tensor& t,
                        const std::vector<int64_t>& expected) {
  bool ok = t.dim() == static_cast<int64_t>(expected.size());
  for (size_t i = 0; ok && i < expected.size(); ++i)
    ok = expected[i] < 0 || t.size(static_cast<int64_t>(i)) == expected[i];
  if (!ok) {
    std::ostringstream want;
    want << "[";
    for (size_t i = 0; i < expected.size(); ++i)
      want << (i ? ", " : "") << (expected[i] < 0 ? std::string("*") : std::to_string(expected[i]));
    want << "]";
    TORCH_CHECK_VALUE(false, op, ": argument '", name, "' must have shape ", want.str(), ", got ",
                      shape_string(t.sizes()));
  }
}

inline void check_cpu_dtype(const char* op, const char* name, const at::Tensor& t,
                            at::ScalarType dtype) {
  TORCH_CHECK_VALUE(t.device().is_cpu(), op, ": argument '", name,
                    "' must be a CPU tensor, got device ", t.device());
  TORCH_CHECK_VALUE(t.scalar_type() == dtype, op, ": argument '", name, "' must have dtype ", dtype,
                    ", got ", t.scalar_type());
}

// The op's main floating-point tensor: float32 or float64, on the CPU.
inline void check_features(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK_VALUE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op,
                    ": argument '", name, "' must be float32 or float64, got ", t.scalar_type());
  check_cpu_dtype(op, name, t, t.scalar_type());
}

// x and y of the same [B, C, H, W] shape and dtype, H, W >= 2 (the SSIM
// window's reflection padding): the image pair of ssim and photometric_error.
// `x_name` / `y_name` name them in errors.
inline void check_image_pair(const char* op, const char* x_name, const at::Tensor& x,
                             const char* y_name, const at::Tensor& y) {
  check_rank(op, x_name, x, 4, "[B, C, H, W]");
  check_shape(op, y_name, y, {x.size(0), x.size(1), x.size(2), x.size(3)});
  check_features(op, x_name, x);
  check_cpu_dtype(op, y_name, y, x.scalar_type());
  TORCH_CHECK_VALUE(x.size(2) >= 2 && x.size(3) >= 2, op, ": argument '", x_name,
                    "' must be at least 2 x 2 pixels (reflection padding), got shape ",
                    shape_string(x.sizes()));
}

}  // namespace mfdgeo
