# @package _global_
# joint_l2loss.yaml (the paper's joint FRM, squared TD loss) on the batched backend with the ego
# of MetaDrive's default car, fitted as a lookup (torchrl_frm.envs.dynamics,
# benchmarks/dynamics_fit.py):
# issue #50's transfer runs. Baseline: joint_l2loss.yaml (kinematic bicycle).
robust: joint_l2loss_calibrated
loss:
  variant: joint
  loss_function: l2
env:
  dynamics: metadrive
