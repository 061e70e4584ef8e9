"""Benchmark of mfdgeo.ops.photometric_error: the fused C++ kernel against the
reference, Monodepth2's composition of SSIM, L1 and the channel mean.

Default: 640 x 192, B = 6, 3 channels, float32, gradients into both images.
`--json` for machines.
"""

import mfdgeo.ops as ops
from benchmarks._harness import run_image_pair_benchmark

if __name__ == "__main__":
    run_image_pair_benchmark("photometric_error", ops.photometric_error, __doc__.splitlines()[0])
