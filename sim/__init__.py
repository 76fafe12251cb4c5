"""Closed-loop simulation in highway-env: scenarios, routes, observations, metrics, the runner.

The policy contract the runner calls is :mod:`sim.policy`; the policies are in :mod:`planner`.
"""
