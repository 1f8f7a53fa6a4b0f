# recipes/cat_frm.py defaults. Override any key on the command line: `loss.variant=critic seed=3`.
# CAT's TD3 settings (shared/notes/cat-protocol.md), with the budget scaled from 1M frames to a
# run of about 10 minutes on 2 CPU cores that ends with a driver (README, "The default run");
# the `paper` comments give CAT's value where it differs.

defaults:
  - _self_
  - profile: null           # a named profile of recipes/profile/ (profile=driver): over these
                            # defaults, under the command line
  - robust: null            # a robust-FRM preset of recipes/robust/ (robust=critic_smooth_l2):
                            # the loss settings of one variant beyond the paper, over the profile
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

hydra:                      # no dated Hydra folder: runs go to output.dir/output.name (runs/<name>)
  run:
    dir: .
  sweep:                    # -m: one run folder per point as above; the grid in multirun.yaml
    dir: ${output.dir}
    subdir: .
  output_subdir: null
  job:
    chdir: false
  help:
    app_name: recipes/cat_frm.py
    header: |
      recipes/cat_frm.py: TD3 (or SAC) with FRM in CAT's adversarial traffic. Writes
      output.dir/<name>/ (record.json, policy.pt, critic.pt, a checkpoint it resumes from).
      Override any key (loss.variant=critic seed=3), pick a profile (profile=driver),
      print the composed config (--cfg job), run a small grid one run after another
      (-m loss.eps=0.02,0.1 seed=0,1).
    footer: |
      Use --hydra-help for Hydra's own flags.

seed: 0
profile: null               # the selected profile's name (set by the profile's file)
robust: null                # the selected robust preset's name (set by the preset's file)
threads: null               # torch CPU threads (null: torch's default); 1 for two runs side by side

env:
  backend: batched          # batched | highway | metadrive (the metadrive extra; env.num_envs=2)
  traffic: reactive         # metadrive: reactive (our traffic model, co-simulated) | replay (logs)
  dynamics: kinematic       # batched ego: kinematic (highway-env's bicycle) | metadrive (its car,
                            # measured: torchrl_frm.envs.dynamics, benchmarks/dynamics_fit.py) |
                            # metadrive_random (that car scaled per episode over its vehicle types) |
                            # metadrive_lag (that car with its yaw-rate transient)
  num_envs: 80              # paper: 1 (CAT); 3.5x the frames/s of 16 (benchmarks/training_loop.py)
  device: auto              # auto (a GPU when there is one) | cpu | cuda | cuda:1 ...
  terminate_on_crash: true  # CAT: false; here a crashed car stops, the rest of its episode is dead
                            # time (docs/recipes.md, driver ablation)
  timeout_terminal: true    # CAT's. The TD target treats running out of the time budget as the
                            # task's end (no bootstrap); the env still reports a truncation
  bank_seed: 0
  faults:                   # sensor faults of the training env (torchrl_frm.envs.faults; 0: none)
    lidar_dropout: 0.0      # fraction of lidar beams that return nothing
    lidar_noise: 0.0        # std of the lidar's range noise [m]
    miss_probability: 0.0   # chance that a vehicle goes unperceived at a step
    miss_duration: 1.0      # mean length of a miss [decisions]
    position_noise: 0.0     # std of perceived vehicles' x, y [m]
    speed_noise: 0.0        # std of perceived vehicles' speed [m/s]
    latency: 0              # the observation of this many decisions ago
    speed_bias: 0.0         # added to the ego's perceived speed [m/s]
    heading_noise: 0.0      # std of the ego's perceived heading [rad]
  fault_split: false        # true: each env carries one of the active faults, a share none
                            # (domain randomisation; SensorFaults.one_per_env)
  reward:                   # per decision step (CAT: 1 per metre, +10 arrival, -10 off road, -1 crash)
    progress: 0.1           # per metre of route progress
    arrival: 10.0
    off_road: -10.0
    crash: -5.0

collector:
  total_frames: 200000      # paper: 1000000
  frames_per_batch: 160     # 2 steps of 80 envs, 20 updates: 8 frames per update
  init_random_frames: 10000 # CAT's
  adversary_slope: 1.8      # CAT's schedule p_adv = min(slope * t / T, cap)
  adversary_cap: 0.9

replay_buffer:
  size: 1000000
  batch_size: 256
  n_steps: 1                # n-step returns (TorchRL MultiStepTransform before the buffer); CAT: 1

optim:
  lr: 3.0e-4
  lr_end_factor: 1.0        # lr decays linearly to lr * this at the last frame (1.0: constant, CAT)
  updates_per_batch: 20     # paper: one update per frame; 23,760 updates in all
  gamma: 0.99
  tau: 0.005
  policy_delay: 2
  fused: true               # fused Adam kernels: the same update rule, fewer small ops

network:
  hidden: [256, 256]
  activation: relu          # relu (CAT) | tanh (TorchRL's MLP default)

loss:
  algorithm: td3            # td3 | sac
  variant: joint            # cat (no FRM) | actor | critic | joint. Joint with the l2 TD loss below
                            # is the robust-critic screening's closest variant (docs/results.md):
                            # it drives like cat; with the Huber loss critic and joint crash
  eps: 0.05                 # l_inf radius of the feature perturbation (paper: 0.05)
  step_size: 0.01           # PGD alpha (paper: 0.01)
  step_ratio: null          # if set, alpha = eps / step_ratio (the paper's 0.05 / 0.01 = 5), also
                            # under the eps warm-up; from a zero start K sign steps move a feature
                            # at most K alpha, so with a fixed alpha every eps >= 0.03 trains alike
  num_steps: 3              # PGD steps K (paper: 3)
  kappa: 1.0                # weight of the adversarial loss against the clean one (worst)
  ball: linf                # linf (the paper) | l2: the perturbation's ball; eps is its radius
  start: zero               # zero (the paper) | random: PGD's start (smooth objectives need random)
  perturb_blocks: null      # null: every feature | a list of observation blocks FRM may perturb
                            # (torchrl_frm.envs.observation.OBSERVATION_LAYOUT)
  critic_objective: worst   # worst (the paper: TD loss at the worst features) | smooth: clean TD
                            # loss + critic_beta * max (Q(f + d) - Q(f))^2
  actor_objective: worst    # worst (the paper: -Q at the worst features) | smooth (SA-DDPG):
                            # -Q(f, mu(f)) + actor_beta * max |mu(f + d) - mu(f)|^2
  critic_beta: 1.0
  actor_beta: 1.0
  loss_function: l2         # the TD loss: l2 (CAT's and Fujimoto's) | smooth_l1 (TorchRL's
                            # default Huber, the study's: profile=driver sets it)
  eps_warmup_frames: 0      # ramp eps linearly from 0 over this many frames (0: off)
  policy_noise: 0.2         # TD3 target smoothing
  noise_clip: 0.5
  exploration_noise: 0.1

adversary_training:         # ATLA / PA-ATLA (frm_recipes.adversarial_training): a learned adversary,
                            # trained against the current victim, perturbs the victim's features in
                            # a share of the training envs; TD3 on its own replay buffer
  share: 0.0                # fraction of training envs attacked (the first round(share * num_envs));
                            # 0: off. The others stay clean, so the victim keeps clean driving
  eps: 0.05                 # l_inf radius on the features (the evaluation's); 0: it perturbs nothing
  parametrisation: direction  # direction (PA-AD: a direction of the victim's action space, realised
                            # by PGD) | perturbation (SA-RL: the perturbation itself)
  schedule: simultaneous    # simultaneous (both learn from every batch) | alternating (ATLA's
                            # phases: only the victim learns, then only the adversary)
  victim_phase_frames: 20000    # alternating: frames per victim phase
  adversary_phase_frames: 20000 # alternating: frames per adversary phase
  pgd_steps: 10             # PA-AD's realising PGD while training (sign steps of eps / 4, zero start)
  init_frames: 5000         # its transitions stored before its first update
  updates_per_batch: 10     # 80 attacked frames per batch of 160: 8 frames per update, as its
                            # standalone training (frm_recipes.adversary)
  batch_size: 256
  lr: 3.0e-4
  exploration_noise: 0.1    # std of the Gaussian noise on its action

eval:
  interval_frames: 10000    # paper: 25000
  policy: online            # online | target: the actor evaluated and saved (TD3's target actor
                            # is a Polyak average of the online one); TD3 logs both every time
  final_window: 3           # record.json's final metrics: mean of the last n evaluations (CAT: 5;
                            # the driver profile and the study keep 5)
  num_scenarios: 100        # test ids 400..400+n-1
  robustness_eps: 0.05
  robustness_batch: 256

compile:                    # as TorchRL's sota recipes
  compile: true             # torch.compile each optimiser's loss + PGD + backward (one graph)
                            # and step; ~40 s to compile, repaid within the default run
  compile_mode: null        # null (torch's default) | reduce-overhead | max-autotune | ...

logger:
  backend: wandb            # wandb | none; wandb runs offline unless W&B is configured
  project: torchrl_frm

output:
  dir: runs
  name: null                # default: <algorithm>_<variant>_eps<eps>_seed<seed>_<config hash>
  checkpoint_interval_frames: 25000  # a checkpoint holds the replay buffer: not too often
