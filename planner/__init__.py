"""Decision making: expert, refinement, MPC projection, the Hydra-NeXt planner, named policies."""
