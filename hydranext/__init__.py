"""The application: the ``hydranext`` command line and the programs it runs.

Evaluation (:mod:`hydranext.evaluate`), data collection (:mod:`hydranext.collect`), head traces,
the traffic survey and the studies; one module per command in :mod:`hydranext.commands`.
"""

import os

# Small LAPACK calls get many times slower with threaded OpenBLAS; pin before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
