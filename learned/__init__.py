"""The learned branches of Hydra-NeXt in torch, and everything needed to train and load them.

- networks: the scene encoder (:mod:`learned.encoder`), the trajectory decoder pi_traj
  (:mod:`learned.pi_traj`), the control decoder pi_ctrl (:mod:`learned.pi_ctrl`) and the
  diffusion policy pi_dp (:mod:`learned.pi_dp`), assembled in :mod:`learned.model`;
- data: the sample layout (:mod:`learned.schema`), reading collections
  (:mod:`learned.collection`), training tensors (:mod:`learned.dataset`), the trajectory
  vocabulary (:mod:`learned.vocabulary`) and the per-anchor labels (:mod:`learned.labels`);
- training (:mod:`learned.train`, :mod:`learned.losses`), the open-loop report
  (:mod:`learned.openloop`) and checkpoints (:mod:`learned.checkpoint`: save, check, load).

The policies that drive with these networks are in :mod:`planner`.
"""
