// Deterministic parallel scatter-add without atomics.
//
// Backward passes of warping ops scatter gradients into source pixels that
// many target pixels read. The target rows are split into one contiguous
// partition per thread; each partition scatters into a buffer of its own
// (partition 0 into the output itself), and the buffers are then added to the
// output in partition order. The result depends only on the number of
// partitions, i.e. on at::get_num_threads(), never on scheduling.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "parallel_grain.h"

namespace mfdgeo {

// One partition per thread, fewer for a small call (parallel_grain.h).
inline int64_t scatter_partitions(int64_t rows, int64_t work_per_row) {
  return thread_shares(rows, work_per_row);
}

// body(partition, row_begin, row_end, buffer) handles rows [row_begin, row_end)
// and adds into `buffer`, which has `out_numel` elements laid out like `out`.
// `partition` (0 .. scatter_partitions(rows, work_per_row) - 1) lets the body
// keep other per-partition sums that the caller reduces in partition order.
// `out` must be zero-initialised (or hold values to accumulate onto).
template <typename scalar_t, typename Body>
void parallel_scatter_rows(int64_t rows, int64_t work_per_row, scalar_t* out, int64_t out_numel,
                           const Body& body) {
  const int64_t parts = scatter_partitions(rows, work_per_row);
  std::vector<scalar_t> scratch(static_cast<size_t>((parts - 1) * out_numel), scalar_t(0));
  at::parallel_for(0, parts, 1, [&](int64_t part_begin, int64_t part_end) {
    for (int64_t p = part_begin; p < part_end; ++p) {
      scalar_t* buffer = p == 0 ? out : scratch.data() + (p - 1) * out_numel;
      body(p, rows * p / parts, rows * (p + 1) / parts, buffer);
    }
  });
  if (parts == 1) return;
  constexpr int64_t kGrain = 1 << 14;
  at::parallel_for(0, out_numel, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = 1; p < parts; ++p) {
      const scalar_t* part = scratch.data() + (p - 1) * out_numel;
#pragma omp simd
      for (int64_t i = begin; i < end; ++i) out[i] += part[i];
    }
  });
}

}  // namespace mfdgeo
