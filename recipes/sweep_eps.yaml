# W&B sweep over FRM's eps (and the variant). On a W&B server, from the repository root:
#   wandb sweep recipes/sweep_eps.yaml        # prints the sweep id
#   wandb agent <entity>/<project>/<sweep id> # on every machine that should run trials
# Without a server: python recipes/sweep_local.py (W&B's own search engine, offline runs).
program: recipes/cat_frm.py
name: frm_eps
method: grid
metric:
  name: eval/adversarial/crash_rate
  goal: minimize
parameters:
  loss.eps:
    values: [0.0, 0.02, 0.05, 0.1]
  loss.step_ratio:
    value: 5                # PGD step eps / 5 (0.01 at the paper's 0.05); a fixed step of 0.01
                            # reaches 0.03 in 3 steps, so 0.05 and 0.1 would train alike
  loss.variant:
    values: [critic, joint]
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
