"""Command-line entry point of the project (``hydranext``)."""

import os

# Small LAPACK calls get many times slower with threaded OpenBLAS; pin before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
