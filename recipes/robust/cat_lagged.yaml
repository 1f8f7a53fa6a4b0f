# @package _global_
# CAT (no FRM, TorchRL's Huber TD loss like the study's cat) on the batched backend with the ego
# of MetaDrive's fitted car and its yaw-rate transient (torchrl_frm.envs.dynamics,
# METADRIVE_YAW_LAG; benchmarks/steering_transient.py): issue #50's transfer runs. Baselines:
# the study's cat (kinematic bicycle) and cat_calibrated.yaml (the same car without the lag).
robust: cat_lagged
loss:
  variant: cat
  loss_function: smooth_l1
env:
  dynamics: metadrive_lag
