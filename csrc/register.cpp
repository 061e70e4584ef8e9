// Op schemas of the mfdgeo library and the Python module mfdgeo._C.
// Each op's CPU kernels register themselves in their own file (<op>.cpp);
// fake (meta) kernels and autograd are registered in Python (mfdgeo/ops).
#include <torch/extension.h>
#include <torch/library.h>

TORCH_LIBRARY(mfdgeo, m) {
  m.def(
      "cost_volume_forward(Tensor target, Tensor sources, Tensor projection, "
      "Tensor depth_bins, int border, bool manydepth=False) -> (Tensor, Tensor)");
  m.def(
      "cost_volume_backward(Tensor grad_cost, Tensor target, Tensor sources, "
      "Tensor projection, Tensor depth_bins, Tensor count, int border, bool manydepth=False) "
      "-> (Tensor, Tensor)");
  m.def(
      "backproject_warp_forward(Tensor source, Tensor depth, Tensor projection, str padding) "
      "-> (Tensor, Tensor)");
  m.def(
      "backproject_warp_backward(Tensor grad_warped, Tensor source, Tensor depth, "
      "Tensor projection, str padding) -> (Tensor, Tensor, Tensor)");
  m.def("ssim_forward(Tensor x, Tensor y) -> Tensor");
  m.def("ssim_backward(Tensor grad_loss, Tensor x, Tensor y) -> (Tensor, Tensor)");
  m.def("photometric_error_forward(Tensor target, Tensor reconstructed, float alpha) -> Tensor");
  m.def(
      "photometric_error_backward(Tensor grad_error, Tensor target, Tensor reconstructed, "
      "float alpha) -> (Tensor, Tensor)");
}

namespace {

std::string build_info() {
  std::string info;
#if defined(_OPENMP)
  info += "openmp=" + std::to_string(_OPENMP);
#else
  info += "openmp=off";
#endif
#if defined(__AVX512F__)
  info += " simd=avx512";
#elif defined(__AVX2__)
  info += " simd=avx2";
#elif defined(__ARM_NEON)
  info += " simd=neon";
#else
  info += " simd=baseline";
#endif
#if defined(__OPTIMIZE__)
  info += " optimized";
#else
  info += " debug";
#endif
  return info;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "mfdgeo C++/OpenMP kernels; the ops are in torch.ops.mfdgeo";
  m.def("build_info", &build_info, "How the extension was compiled (OpenMP, SIMD level, optimisation)");
}
