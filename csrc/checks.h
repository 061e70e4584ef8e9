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

// `expected` uses -1 for "any size".
inline void check_shape(const char* op, const char* name, const at::Tensor& t,
                        const std::vector<int64_t>& expected) {
  bool ok = t.dim() == static_cast<int64_t>(expected.size());
  for (size_t i = 0; ok && i < expected.size(); ++i)
    ok = expected[i] < 0 || t.size(static_cast<int64_t>(i)) == expected[i];
  if (!ok) {
    std::ostringstream want;
    want << "[";
    for (size_t i = 0; i < expected.size(); ++i) {
      want << (i ? ", " : "");
      if (expected[i] < 0) want << "*"; else want << expected[i];
    }
    want << "]";
    TORCH_CHECK_VALUE(false, op, ": argument '", name, "' must have shape ", want.str(),
                      ", got ", shape_string(t.sizes()));
  }
}

inline void check_cpu_dtype(const char* op, const char* name, const at::Tensor& t,
                            at::ScalarType dtype) {
  TORCH_CHECK_VALUE(t.device().is_cpu(), op, ": argument '", name,
                    "' must be a CPU tensor, got device ", t.device());
  TORCH_CHECK_VALUE(t.scalar_type() == dtype, op, ": argument '", name, "' must have dtype ",
                    dtype, ", got ", t.scalar_type());
}

// The op's main floating-point tensor: float32 or float64, on the CPU.
inline void check_features(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK_VALUE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op,
                    ": argument '", name, "' must be float32 or float64, got ", t.scalar_type());
  check_cpu_dtype(op, name, t, t.scalar_type());
}

}  // namespace mfdgeo
