"""Benchmark of mfdgeo.ops.ssim: the C++ kernel against the reference
(Monodepth2's SSIM module).

Default: 640 x 192, B = 6, 3 channels, float32, gradients into both images.
`--json` for machines.
"""

import mfdgeo.ops as ops
from benchmarks._harness import run_image_pair_benchmark

if __name__ == "__main__":
    run_image_pair_benchmark("ssim", ops.ssim, __doc__.splitlines()[0])
