"""OpenMP's wait policy for the command lines.

torch's CPU kernels (and this project's) run their parallel regions on an
OpenMP team. By default a thread that finishes its share spins for a while
at the region's end; on a machine whose other cores are busy, the spinning
thread holds a core that its descheduled partner needs, and every region
waits for that partner. Measured on this project's 2-core machine with one
competing CPU-bound process, a 2-thread ManyDepth step (192 x 64, B = 4)
took 3.6x its idle time with the default policy and 1.65x with
``OMP_WAIT_POLICY=PASSIVE`` (``benchmarks/busy_machine.py``).

The OpenMP runtime reads the variable once, when torch loads it, so the
command lines set it before they import torch, unless the user set it.
Importing the library changes nothing.
"""

from __future__ import annotations

import os
import sys

WAIT_POLICY = "OMP_WAIT_POLICY"


def passive_waiting_by_default() -> str | None:
    """Sets ``OMP_WAIT_POLICY=PASSIVE`` when neither the user nor an earlier
    import of torch decided it; returns the policy in effect (None: torch's
    runtime started before, with whatever the environment held then)."""
    if "torch" in sys.modules:
        return os.environ.get(WAIT_POLICY)
    return os.environ.setdefault(WAIT_POLICY, "PASSIVE")
