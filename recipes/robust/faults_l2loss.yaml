# @package _global_
# The domain-randomisation baseline: cat with the squared TD loss (cat_l2loss.yaml) trained on
# faulty sensors, each of the 80 training envs carrying one of the seven faults of
# recipes/study/measure_faults.py at its middle severity (MIDDLE there), 10 envs each, and 10 envs
# none (env.fault_split). Evaluation during training is fault-free, as for every run.
robust: faults_l2loss
loss:
  variant: cat
  loss_function: l2
env:
  fault_split: true
  faults:
    lidar_dropout: 0.5      # fraction of beams
    lidar_noise: 4.0        # m
    miss_probability: 0.5   # per step, mean miss 3 decisions
    miss_duration: 3.0
    position_noise: 4.0     # m
    speed_noise: 4.0        # m/s
    latency: 0.2            # s
    speed_bias: -4.0        # m/s
    heading_noise: 0.1      # rad
