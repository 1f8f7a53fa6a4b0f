# @package _global_
# joint_l2loss.yaml (the paper's joint FRM, squared TD loss) on the batched backend with the ego
# of MetaDrive's fitted car, scaled per episode over MetaDrive's vehicle types
# (torchrl_frm.envs.dynamics.VEHICLE_RANGES):
# issue #50's transfer runs. Baseline: joint_l2loss.yaml (kinematic bicycle).
robust: joint_l2loss_randomised
loss:
  variant: joint
  loss_function: l2
env:
  dynamics: metadrive_random
