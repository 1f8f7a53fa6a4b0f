# @package _global_
# joint_l2loss.yaml (the paper's joint FRM, squared TD loss) on the batched backend with the ego
# of MetaDrive's fitted car and its yaw-rate transient (torchrl_frm.envs.dynamics,
# METADRIVE_YAW_LAG): issue #50's transfer runs. Baseline: joint_l2loss.yaml (kinematic bicycle).
robust: joint_l2loss_lagged
loss:
  variant: joint
  loss_function: l2
env:
  dynamics: metadrive_lag
