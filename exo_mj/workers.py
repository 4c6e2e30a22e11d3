"""Settings for worker processes that each run one single-threaded simulation.

A simulation is single-threaded, but numpy's OpenBLAS starts a thread per core and lets it
spin after each call (the set-up of every run solves small linear systems: the reference
filter's matrix exponential, the human-motion spline).  Two such workers on two cores then
fight over the cores: measured here, two processes ran 1.29× faster than one instead of
1.9×.  Spawned workers inherit the parent's environment, so setting the thread counts before
starting a pool fixes it; the parent's own numpy, already loaded, is unaffected.
"""

from __future__ import annotations

import os

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_workers() -> None:
    """Make processes spawned from now on use one BLAS/OpenMP thread (unless the user set one)."""
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
