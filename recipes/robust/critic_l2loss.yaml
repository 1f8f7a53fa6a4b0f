# @package _global_
# The paper's critic-side FRM (l_inf 0.05, 3 sign steps of 0.01) with the squared TD loss of CAT
# and Fujimoto's TD3 instead of TorchRL's default Huber (smooth_l1). Baseline: cat_l2loss.yaml.
robust: critic_l2loss
loss:
  variant: critic
  loss_function: l2
