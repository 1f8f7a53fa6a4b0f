# @package _global_
# PA-ATLA without FRM: cat with the squared TD loss (cat_l2loss.yaml), trained while a learned
# PA-AD adversary (TD3, direction parametrisation, l_inf 0.05: the evaluation's ball), trained
# against the current victim, perturbs its features in half of the training envs
# (frm_recipes.adversarial_training). Baseline: cat_l2loss.yaml.
robust: atla_l2loss
loss:
  variant: cat
  loss_function: l2
adversary_training:
  share: 0.5
  eps: 0.05
  parametrisation: direction
  schedule: simultaneous
