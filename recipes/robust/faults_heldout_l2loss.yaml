# @package _global_
# The held-out test of the domain-randomisation baseline (faults_l2loss.yaml): cat with the squared
# TD loss trained on 4 of the 7 sensor faults, at the same middle severities, 16 of the 80 training
# envs each and 16 none (env.fault_split). Held out, one per sensor channel whose other faults it
# does train on: lidar dropout (lidar range noise trained), detector noise (missed detections
# trained) and the ego's speed bias (latency and heading noise trained). Measured on the held-out
# three, it tells fault memorisation from robustness. Baseline: cat_l2loss.yaml.
robust: faults_heldout_l2loss
loss:
  variant: cat
  loss_function: l2
env:
  fault_split: true
  faults:
    lidar_noise: 4.0        # m
    miss_probability: 0.5   # per step, mean miss 3 decisions
    miss_duration: 3.0
    latency: 0.2            # s
    heading_noise: 0.1      # rad
