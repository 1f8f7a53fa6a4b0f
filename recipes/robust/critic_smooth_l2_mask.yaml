# @package _global_
# critic_smooth_l2.yaml with only the perception blocks perturbable (ego state and navigation,
# route left included, stay clean: the penalty cannot prune the features that set the horizon).
robust: critic_smooth_l2_mask
loss:
  loss_function: smooth_l1  # the screening's (TorchRL's default Huber)
  variant: critic
  critic_objective: smooth
  critic_beta: 1.0
  ball: l2
  eps: 0.11
  step_size: 0.055
  start: random
  perturb_blocks: [side_detector, lane_detector, lidar, nearest_vehicles]
