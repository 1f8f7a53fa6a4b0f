# @package _global_
# CAT (no FRM, TorchRL's Huber TD loss like the study's cat) on the batched backend with the ego
# of MetaDrive's default car, fitted as a lookup (torchrl_frm.envs.dynamics,
# benchmarks/dynamics_fit.py):
# issue #50's transfer runs. Baseline: the study's cat (kinematic bicycle).
robust: cat_calibrated
loss:
  variant: cat
  loss_function: smooth_l1
env:
  dynamics: metadrive
