# @package _global_
# SA-DDPG's actor regulariser with a clean critic: -Q(f, mu(f)) + beta max |mu(f + d) - mu(f)|^2
# over the l_inf ball of the evaluation attacks (0.05), 3 sign steps of 0.04 from a random start
# (they cross the ball's diameter), beta 1 (SA-DDPG's order of magnitude; not tuned here).
robust: actor_smooth
loss:
  loss_function: smooth_l1  # the screening's (TorchRL's default Huber)
  variant: actor
  actor_objective: smooth
  actor_beta: 1.0
  eps: 0.05
  step_size: 0.04
  start: random
