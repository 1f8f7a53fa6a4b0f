# @package _global_
# The driver profile: TD3 without FRM (variant cat) in CAT's adversarial traffic, on the budget
# that met (or came nearest) the driver targets (docs/recipes.md, "A driver at CAT's level").
# The study selects it and sets loss.variant: `python recipes/cat_frm.py profile=driver seed=1`.
profile: driver
loss:
  variant: cat
  loss_function: smooth_l1  # the study's TD loss (TorchRL's default Huber), whatever the default
env:
  timeout_terminal: true    # CAT's: without it the policy turns timid late in training (ablation)
collector:
  total_frames: 250000      # CAT: 1M; 240k frames after the 10k random warm-up
optim:
  updates_per_batch: 38     # 57,000 updates in all (the budget: <= 60,000)
eval:
  final_window: 5           # CAT's: the study's figures are the mean of the last 5 evaluations
output:
  checkpoint_interval_frames: 5000
compile:
  compile: false            # the study's cells trained eager (their saved configs say so)
