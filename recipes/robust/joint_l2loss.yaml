# @package _global_
# The paper's joint FRM (critic side maximises the TD loss, actor side minimises Q; l_inf 0.05,
# 3 sign steps of 0.01) with the squared TD loss: critic_l2loss.yaml plus the actor side.
# Baseline: cat_l2loss.yaml.
robust: joint_l2loss
loss:
  variant: joint
  loss_function: l2
