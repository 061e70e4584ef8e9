// Small arithmetic helpers shared by the kernels.
//
// The extension is compiled with -ffp-contract=off, so the compiler never
// fuses a multiply and an add on its own: results do not depend on the
// compiler's choices, and identities such as ssim(x, x) == 0 and
// ssim(x, y) == ssim(y, x) hold exactly. Hot loops ask for fused
// multiply-adds explicitly with multiply_add, which is one instruction where
// the target has FMA and a plain multiply and add elsewhere.
#pragma once

#include <cmath>

namespace mfdgeo {

template <typename T>
inline T multiply_add(T a, T b, T c) {
#if defined(__FMA__) || defined(__ARM_FEATURE_FMA)
  return std::fma(a, b, c);
#else
  return a * b + c;
#endif
}

// wa * a + wb * b + wc * c + wd * d: one bilinear sample from its four taps.
template <typename T>
inline T bilinear_blend(T wa, T a, T wb, T b, T wc, T c, T wd, T d) {
  return multiply_add(wd, d, multiply_add(wc, c, multiply_add(wb, b, wa * a)));
}

// Sum of N lanes as a tree of half-width vector adds (N a power of two): an
// `omp simd reduction` reduces in order, a chain of N dependent adds.
template <typename T, int N>
inline T reduce_lanes(T* lanes) {
  if constexpr (N == 1) {
    return lanes[0];
  } else {
#pragma omp simd
    for (int l = 0; l < N / 2; ++l) lanes[l] += lanes[l + N / 2];
    return reduce_lanes<T, N / 2>(lanes);
  }
}

}  // namespace mfdgeo
