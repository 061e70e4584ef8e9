// How finely the kernels' parallel loops split their work.
//
// Below kMinWorkPerThread units of work (pixel-channels; pixel-bins for the
// cost volume) a share is not worth waking a thread for: a small call runs on
// the calling thread alone. Measured on a 2-core machine
// (benchmarks/op_threads.py, OMP_WAIT_POLICY=PASSIVE): the warp and the
// photometric error of 3-channel images ran slower on 2 threads than on 1 up
// to about 2,000 pixels (6,000 units) and faster from about 8,000 pixels
// (24,000 units). On a busy machine a parallel region also waits for its
// descheduled thread, so a small call that stays on one thread never does.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>

namespace mfdgeo {

constexpr int64_t kMinWorkPerThread = 1 << 13;

// at::parallel_for's grain size for items of `work_per_item` units each: it
// gives every thread at least that many items.
inline int64_t grain_for(int64_t work_per_item) {
  return std::max<int64_t>(1, kMinWorkPerThread / std::max<int64_t>(1, work_per_item));
}

// How many threads' shares `items` items of `work_per_item` units make: at
// most the threads, at least 1.
inline int64_t thread_shares(int64_t items, int64_t work_per_item) {
  const int64_t by_work = items * work_per_item / kMinWorkPerThread;
  return std::max<int64_t>(1, std::min({items, by_work, int64_t{at::get_num_threads()}}));
}

}  // namespace mfdgeo
