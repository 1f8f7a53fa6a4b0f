# @package _global_
# The smooth critic objective in an l_inf ball on the perception blocks. Radius 0.03: the
# farthest the paper's 3 steps of 0.01 move a feature from a zero start, so the first-order
# penalty (0.03 |grad Q|_1)^2 matches the paper's strength; steps of 0.02 cross the ball's
# diameter (0.06) in 3 steps from a random start.
robust: critic_smooth_linf_mask
loss:
  loss_function: smooth_l1  # the screening's (TorchRL's default Huber)
  variant: critic
  critic_objective: smooth
  critic_beta: 1.0
  ball: linf
  eps: 0.03
  step_size: 0.02
  start: random
  perturb_blocks: [side_detector, lane_detector, lidar, nearest_vehicles]
