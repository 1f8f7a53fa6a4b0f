# @package _global_
# Critic-side FRM with the smooth objective: clean TD loss + beta max (Q(f + d) - Q(f))^2 over an
# l2 ball of radius 0.11 (as critic_l2ball_mask.yaml: the paper's first-order strength), 3
# normalised steps of 0.055 from a random start, beta 1 (the penalty and the TD loss weighed alike).
robust: critic_smooth_l2
loss:
  loss_function: smooth_l1  # the screening's (TorchRL's default Huber)
  variant: critic
  critic_objective: smooth
  critic_beta: 1.0
  ball: l2
  eps: 0.11
  step_size: 0.055
  start: random
