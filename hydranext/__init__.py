"""The application: the ``hydranext`` command line, the drop-in :class:`Agent`, the programs.

Evaluation (:mod:`hydranext.evaluate`), data collection (:mod:`hydranext.collect`), head traces,
the traffic survey and the studies; one module per command in :mod:`hydranext.commands`.
"""

import os

# Small LAPACK calls get many times slower with threaded OpenBLAS; pin before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__all__ = ["Agent"]


def __getattr__(name: str):
    """Load :class:`hydranext.agent.Agent` on first use (the CLI does not import torch for it)."""
    if name == "Agent":
        from hydranext.agent import Agent

        return Agent
    raise AttributeError(f"module 'hydranext' has no attribute {name!r}")
