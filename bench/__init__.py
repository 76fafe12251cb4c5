"""Benchmarks that print JSON and a readable table, run by ``hydranext bench TARGET``.

- :mod:`bench.trackers`: PID, LQR and MPC on reference manoeuvres (tracking error, solve time);
- :mod:`bench.planner`: the Hydra-NeXt planning step per stage, one thread;
- :mod:`bench.sim`: simulator and closed-loop steps per second;
- :mod:`bench.estimation`: the EKFs' estimation error under sensor noise;
- :mod:`bench.figures`: the README pictures (``hydranext figures``).

Timings are medians over repeated runs with torch and BLAS threads pinned to one; nothing here
is asserted in a test.
"""
