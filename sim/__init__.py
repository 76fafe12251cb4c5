"""Closed-loop simulation in highway-env: scenarios, routes, seeds and baseline policies."""
