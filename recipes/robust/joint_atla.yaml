# @package _global_
# FRM and PA-ATLA together: joint_l2loss.yaml (the paper's joint FRM with the squared TD loss),
# trained while a learned PA-AD adversary (TD3, direction parametrisation, l_inf 0.05), trained
# against the current victim, perturbs its features in half of the training envs
# (frm_recipes.adversarial_training). Baselines: joint_l2loss.yaml, atla_l2loss.yaml.
robust: joint_atla
loss:
  variant: joint
  loss_function: l2
adversary_training:
  share: 0.5
  eps: 0.05
  parametrisation: direction
  schedule: simultaneous
