# @package _global_
# Critic-side FRM (the paper's worst-case TD loss) in an l2 ball, perturbing the perception blocks
# only. Radius 0.11: the paper's first-order penalty is K alpha |grad Q|_1 = 0.03 |grad Q|_1, and
# on cat's critic |grad Q|_1 / |grad Q|_2 is 3.6-3.9, so 0.03 x 3.7 = 0.11 penalises as much in l2.
# Two normalised steps of 0.055 reach the sphere; the third moves along it.
robust: critic_l2ball_mask
loss:
  loss_function: smooth_l1  # the screening's (TorchRL's default Huber)
  variant: critic
  ball: l2
  eps: 0.11
  step_size: 0.055
  perturb_blocks: [side_detector, lane_detector, lidar, nearest_vehicles]
