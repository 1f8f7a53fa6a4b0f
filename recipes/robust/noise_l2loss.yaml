# @package _global_
# The noise-training baseline of joint_l2loss.yaml: the same sides, ball (l_inf 0.05) and squared
# TD loss, with the worst case replaced by uniform noise in the ball (PGD with 0 steps from a random
# start): the critic fits its TD target at noisy features, the actor maximises Q at noisy features.
# If it drives as robustly as joint_l2loss, FRM's PGD steps buy nothing. Baseline: cat_l2loss.yaml.
robust: noise_l2loss
loss:
  variant: joint
  loss_function: l2
  eps: 0.05
  num_steps: 0
  start: random
