# The study's eps sweep (docs/results.md): joint FRM at eps 0.02 and 0.1, seeds 0-2, on the
# driver profile, the PGD step scaled with eps (eps 0.05 comes from the study grid,
# recipes/study/train.py, whose step 0.01 is 0.05 / 5). Runs land in
# results/study/sweep/ (checkpoints there are git-ignored); recipes/study/report.py plots them.
#   python recipes/sweep_local.py --sweep recipes/study/sweep_eps.yaml --jobs 2 threads=1
#   python recipes/study/measure.py results/study/sweep/*/   # value deviation and bias per run
#   wandb sweep recipes/study/sweep_eps.yaml   # or with a W&B server, then `wandb agent ...`
program: recipes/cat_frm.py
name: study_eps
method: grid
metric:
  name: eval/adversarial/crash_rate
  goal: minimize
parameters:
  profile:
    value: driver
  loss.variant:
    value: joint
  loss.eps:
    values: [0.02, 0.1]
  loss.step_ratio:
    value: 5                # alpha = eps / 5 (the grid's 0.01 at 0.05): with the paper's fixed
                            # 0.01, 3 steps reach 0.03 and eps 0.1 would train as 0.05 does
  seed:
    values: [0, 1, 2]
  output.dir:
    value: results/study/sweep
  logger.backend:
    value: none
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
