"""Every Triton kernel compiled ahead of time for GPU targets, with no GPU
(``python -m mfdgeo.cli.compile_triton [--op cost_volume] [--capability 90]``;
default: every op's kernels for sm_80 and sm_90). One line per kernel and
target; exit 1 if any fails to compile, 2 under TRITON_INTERPRET=1."""

import sys

from mfdgeo.ops._triton.aot import main

if __name__ == "__main__":
    sys.exit(main())
