# @package _global_
# CAT (no FRM) with the squared TD loss: the baseline of critic_l2loss.yaml.
robust: cat_l2loss
loss:
  variant: cat
  loss_function: l2
