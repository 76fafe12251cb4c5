"""Every policy: expert, idm, route followers, the learned branches, Hydra-NeXt, MPC projection.

:mod:`planner.registry` builds them by name (``hydranext eval --policy NAME``).
"""
