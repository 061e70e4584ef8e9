// The mfdgeo op library's own entries and the Python module that loads it.
//
// Each op's schema and CPU kernels are in its <op>.cpp (TORCH_LIBRARY_FRAGMENT
// and TORCH_LIBRARY_IMPL); fake kernels and autograd are registered in Python
// (mfdgeo/ops). This file holds the one TORCH_LIBRARY(mfdgeo, ...), for what
// belongs to no op, and the module init function. Importing the module runs
// the static registrations of every translation unit; the module itself is
// empty (build_info is an op, torch.ops.mfdgeo.build_info()), so it needs no
// pybind11.
#include <Python.h>
#include <torch/library.h>
#include <torch/version.h>

#include <string>

namespace mfdgeo {
namespace {

// How the extension was compiled, one "key=value" or flag per word:
//   openmp=<_OPENMP date>|off simd=avx512|avx2|neon|baseline optimized|debug torch=<M.m.p>
// e.g. "openmp=201511 simd=avx512 optimized torch=2.13.0". torch= is the
// version of the headers it was compiled against, for the loader to compare
// with torch.__version__ (a mismatch is an ABI mismatch).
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
  info += " torch=" + std::to_string(TORCH_VERSION_MAJOR) + "." +
          std::to_string(TORCH_VERSION_MINOR) + "." + std::to_string(TORCH_VERSION_PATCH);
  return info;
}

}  // namespace

// build_info has no tensor argument, hence no device to dispatch on: a
// catch-all kernel (CompositeImplicitAutograd) serves every device.
TORCH_LIBRARY(mfdgeo, m) { m.def("build_info() -> str", &build_info); }

}  // namespace mfdgeo

// torch.utils.cpp_extension defines TORCH_EXTENSION_NAME as the module's last
// name component: _C for setup.py's mfdgeo._C, mfdgeo_C_<hash> for the JIT
// build in mfdgeo/ops/_loader.py. Python looks up PyInit_<that name>.
#ifndef TORCH_EXTENSION_NAME
#define TORCH_EXTENSION_NAME _C
#endif
#define MFDGEO_CONCAT_(a, b) a##b
#define MFDGEO_CONCAT(a, b) MFDGEO_CONCAT_(a, b)  // expands the macro arguments first
#define MFDGEO_STRINGIFY_(a) #a
#define MFDGEO_STRINGIFY(a) MFDGEO_STRINGIFY_(a)

// PyMODINIT_FUNC is extern "C", exported, returning PyObject*.
PyMODINIT_FUNC MFDGEO_CONCAT(PyInit_, TORCH_EXTENSION_NAME)(void) {
  static PyModuleDef module = {
      PyModuleDef_HEAD_INIT,
      MFDGEO_STRINGIFY(TORCH_EXTENSION_NAME),  // Python prefixes the package (mfdgeo.)
      "mfdgeo C++/OpenMP kernels; the ops are in torch.ops.mfdgeo",
      -1,  // no per-module state
  };
  return PyModule_Create(&module);
}
