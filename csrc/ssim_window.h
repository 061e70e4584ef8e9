// Shared SSIM machinery of ssim.cpp and photometric_error.cpp: Monodepth2's
// SSIM loss map clamp((1 - SSIM) / 2, 0, 1) with 3x3 means over a
// reflection-padded image, C1 = 0.01^2, C2 = 0.03^2, on [H, W] planes of
// NCHW tensors (H, W >= 2, as reflection padding needs).
//
// The 3x3 mean is separable: a reflected 3-tap row sum, then a reflected
// 3-tap column sum, / 9. The backward pass needs the adjoint of that filter,
// which is the zero-padded 3-tap sum plus the reflected taps folded back:
// in 1-D, reflection sends tap -1 of sample 0 to sample 1 and tap n of
// sample n-1 to sample n-2.
#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

namespace mfdgeo {
namespace ssim_window {

constexpr double kC1 = 0.01 * 0.01;
constexpr double kC2 = 0.03 * 0.03;
constexpr int kMoments = 5;  // E[x], E[y], E[x^2], E[y^2], E[xy]

inline int64_t reflect(int64_t i, int64_t n) { return i < 0 ? -i : (i >= n ? 2 * (n - 1) - i : i); }

// out[u] = in[reflect(u - 1)] + in[u] + in[reflect(u + 1)], n >= 2.
template <typename T>
inline void reflected_sum3(const T* in, T* out, int64_t n) {
  out[0] = in[0] + 2 * in[1];
#pragma omp simd
  for (int64_t u = 1; u < n - 1; ++u) out[u] = in[u - 1] + in[u] + in[u + 1];
  out[n - 1] = in[n - 1] + 2 * in[n - 2];
}

// The adjoint of reflected_sum3: out[q] = sum_p [q is a tap of p] in[p].
template <typename T>
inline void reflected_sum3_adjoint(const T* in, T* out, int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    out[q] = in[q] + (q > 0 ? in[q - 1] : T(0)) + (q + 1 < n ? in[q + 1] : T(0));
  }
  out[1] += in[0];
  out[n - 2] += in[n - 1];
}

template <typename T>
inline void add_row(const T* in, T* out, int64_t n) {
#pragma omp simd
  for (int64_t u = 0; u < n; ++u) out[u] += in[u];
}

// Row sums of the five products for rows [lo, hi] of one plane; row r's
// moment m lives at sums[((r - lo) * kMoments + m) * W].
template <typename T>
struct RowSums {
  int64_t lo = 0, W = 0;
  std::vector<T> sums, products;

  const T* row(int64_t r, int m) const { return sums.data() + ((r - lo) * kMoments + m) * W; }

  void compute(const T* x, const T* y, int64_t W_, int64_t lo_, int64_t hi) {
    lo = lo_;
    W = W_;
    sums.resize(static_cast<size_t>((hi - lo + 1) * kMoments * W));
    products.resize(static_cast<size_t>(kMoments * W));
    for (int64_t r = lo; r <= hi; ++r) {
      const T* xr = x + r * W;
      const T* yr = y + r * W;
      T* p = products.data();
#pragma omp simd
      for (int64_t u = 0; u < W; ++u) {
        p[u] = xr[u];
        p[W + u] = yr[u];
        p[2 * W + u] = xr[u] * xr[u];
        p[3 * W + u] = yr[u] * yr[u];
        p[4 * W + u] = xr[u] * yr[u];
      }
      for (int m = 0; m < kMoments; ++m)
        reflected_sum3(p + m * W, sums.data() + ((r - lo) * kMoments + m) * W, W);
    }
  }
};

// The five 3x3 means of output row v; `sums` must hold rows reflect(v +- 1).
template <typename T>
inline void window_means(const RowSums<T>& sums, int64_t v, int64_t H, T* means /* [5][W] */) {
  const int64_t up = reflect(v - 1, H), down = reflect(v + 1, H), W = sums.W;
  const T ninth = T(1) / T(9);
  for (int m = 0; m < kMoments; ++m) {
    const T *a = sums.row(up, m), *b = sums.row(v, m), *c = sums.row(down, m);
    T* out = means + m * W;
#pragma omp simd
    for (int64_t u = 0; u < W; ++u) out[u] = (a[u] + b[u] + c[u]) * ninth;
  }
}

// Loss and its gradient with respect to the five means at one pixel.
template <typename T>
struct PixelSsim {
  T loss;
  bool passes_gradient;  // clamp's gradient mask: 0 <= (1 - SSIM) / 2 <= 1
  T numerator, denominator, a1, a2, b1, b2;

  PixelSsim(T mx, T my, T exx, T eyy, T exy) {
    const T c1 = static_cast<T>(kC1), c2 = static_cast<T>(kC2);
    const T sx = exx - mx * mx, sy = eyy - my * my, sxy = exy - mx * my;
    a1 = 2 * mx * my + c1;
    a2 = 2 * sxy + c2;
    b1 = mx * mx + my * my + c1;
    b2 = sx + sy + c2;
    numerator = a1 * a2;
    denominator = b1 * b2;
    const T raw = (1 - numerator / denominator) / 2;
    passes_gradient = raw >= 0 && raw <= 1;
    loss = std::min(std::max(raw, T(0)), T(1));
  }
};

// Loss rows [v0, v1) of one plane: row v's H x W loss goes to loss + v * W.
// `scratch` and `means` are reused between calls.
template <typename T>
void loss_rows(const T* x, const T* y, int64_t H, int64_t W, int64_t v0, int64_t v1,
               RowSums<T>* scratch, std::vector<T>* means, T* loss) {
  scratch->compute(x, y, W, std::max<int64_t>(v0 - 1, 0), std::min<int64_t>(v1, H - 1));
  means->resize(static_cast<size_t>(kMoments * W));
  T* m = means->data();
  for (int64_t v = v0; v < v1; ++v) {
    window_means(*scratch, v, H, m);
    T* out = loss + v * W;
    for (int64_t u = 0; u < W; ++u)
      out[u] = PixelSsim<T>(m[u], m[W + u], m[2 * W + u], m[3 * W + u], m[4 * W + u]).loss;
  }
}

// Adds d(sum_p grad[p] * loss[p]) / dx and / dy of one plane to grad_x, grad_y.
template <typename T>
void backward_plane(const T* x, const T* y, const T* grad, int64_t H, int64_t W, T* grad_x,
                    T* grad_y) {
  // Coefficient maps: d loss / d mean, already times 1/9 (the mean's weight):
  // 0: E[x], 1: E[y], 2: E[x^2] (= E[y^2]'s), 3: E[xy].
  constexpr int kMaps = 4;
  const int64_t plane = H * W;
  std::vector<T> maps(static_cast<size_t>(kMaps * plane)),
      column(static_cast<size_t>(kMaps * plane));
  std::vector<T> means(static_cast<size_t>(kMoments * W));
  RowSums<T> sums;
  sums.compute(x, y, W, 0, H - 1);
  const T ninth = T(1) / T(9);
  for (int64_t v = 0; v < H; ++v) {
    window_means(sums, v, H, means.data());
    const T* m = means.data();
    for (int64_t u = 0; u < W; ++u) {
      const T mx = m[u], my = m[W + u];
      const PixelSsim<T> s(mx, my, m[2 * W + u], m[3 * W + u], m[4 * W + u]);
      const T g_ssim = s.passes_gradient ? -grad[v * W + u] / 2 : T(0);  // d loss / d SSIM
      const T g_num = g_ssim / s.denominator;
      const T g_den = -g_ssim * s.numerator / (s.denominator * s.denominator);
      // N = a1 a2: dN/dmx = 2 my (a2 - a1), dN/dE[xy] = 2 a1.
      // D = b1 b2: dD/dmx = 2 mx (b2 - b1), dD/dE[x^2] = dD/dE[y^2] = b1.
      const int64_t i = v * W + u;
      maps[i] = (g_num * 2 * my * (s.a2 - s.a1) + g_den * 2 * mx * (s.b2 - s.b1)) * ninth;
      maps[plane + i] = (g_num * 2 * mx * (s.a2 - s.a1) + g_den * 2 * my * (s.b2 - s.b1)) * ninth;
      maps[2 * plane + i] = g_den * s.b1 * ninth;
      maps[3 * plane + i] = g_num * 2 * s.a1 * ninth;
    }
  }
  // Adjoint of the separable window: columns (whole rows at a time), then rows.
  for (int map = 0; map < kMaps; ++map) {
    T* in = maps.data() + map * plane;
    T* out = column.data() + map * plane;
    for (int64_t q = 0; q < H; ++q) {
      const T* above = q > 0 ? in + (q - 1) * W : nullptr;
      const T* below = q + 1 < H ? in + (q + 1) * W : nullptr;
      const T* here = in + q * W;
      T* o = out + q * W;
#pragma omp simd
      for (int64_t u = 0; u < W; ++u) o[u] = here[u];
      if (above) add_row(above, o, W);
      if (below) add_row(below, o, W);
    }
    add_row(in, out + W, W);                          // row 0's tap -1 is row 1
    add_row(in + (H - 1) * W, out + (H - 2) * W, W);  // row H-1's tap H is row H-2
    for (int64_t v = 0; v < H; ++v) reflected_sum3_adjoint(out + v * W, in + v * W, W);
  }
  const T *gmx = maps.data(), *gmy = maps.data() + plane, *gsq = maps.data() + 2 * plane,
          *gxy = maps.data() + 3 * plane;
#pragma omp simd
  for (int64_t i = 0; i < plane; ++i) {
    grad_x[i] += gmx[i] + 2 * x[i] * gsq[i] + y[i] * gxy[i];
    grad_y[i] += gmy[i] + 2 * y[i] * gsq[i] + x[i] * gxy[i];
  }
}

// Compiled once, in ssim_window.cpp: where GCC compiles these hot loops
// inside an op's translation unit, what else that unit holds (its op
// registration) changed their code and made the backward 50 % slower.
#define MFDGEO_SSIM_WINDOW_INSTANCES(EXTERN, T)                                             \
  EXTERN template void loss_rows<T>(const T*, const T*, int64_t, int64_t, int64_t, int64_t, \
                                    RowSums<T>*, std::vector<T>*, T*);                      \
  EXTERN template void backward_plane<T>(const T*, const T*, const T*, int64_t, int64_t, T*, T*);
MFDGEO_SSIM_WINDOW_INSTANCES(extern, float)
MFDGEO_SSIM_WINDOW_INSTANCES(extern, double)

}  // namespace ssim_window
}  // namespace mfdgeo
