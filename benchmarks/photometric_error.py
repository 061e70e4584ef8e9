"""Benchmark of mfdgeo.ops.photometric_error: the fused C++ kernel against the
reference, Monodepth2's composition of SSIM, L1 and the channel mean.

Default: 640 x 192, B = 6, 3 channels, float32, gradients into both images.
`--json` for machines.
"""

from __future__ import annotations

from _harness import (
    Case,
    add_shape_arguments,
    base_parser,
    describe_image_pair,
    image_pair_inputs,
    main,
)

import mfdgeo.ops as ops

CASE = Case(
    "photometric_error",
    describe_image_pair,
    image_pair_inputs,
    lambda i, b: ops.photometric_error(i["target"], i["reconstructed"], backend=b),
)


def parser():
    p = base_parser(__doc__.splitlines()[0])
    add_shape_arguments(p, 6, 192, 640, channels=3)
    return p


if __name__ == "__main__":
    main(CASE, parser())
