# @package _global_
# CAT (no FRM, TorchRL's Huber TD loss like the study's cat) on the batched backend with the ego
# of MetaDrive's fitted car, scaled per episode over MetaDrive's vehicle types
# (torchrl_frm.envs.dynamics.VEHICLE_RANGES):
# issue #50's transfer runs. Baseline: the study's cat (kinematic bicycle).
robust: cat_randomised
loss:
  variant: cat
  loss_function: smooth_l1
env:
  dynamics: metadrive_random
