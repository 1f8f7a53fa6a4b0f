# recipes/audit.py: the robustness audit of a saved policy (torchrl_frm.audit), beside the committed
# variants. Override any key on the command line: `run=results/study/cat_seed0 audit.scenes=20`.
run: null                 # a finished run folder of recipes/cat_frm.py (record.json, policy.pt, critic.pt)
out: null                 # where the JSON, card and figure go (null: <run>/audit_card/)
compare: results/study    # the committed runs to place it beside (null: none)
compare_variants: [cat, cat_l2loss, joint_l2loss, actor_smooth, atla_l2loss, joint_atla]
transfer_from: results/study/cat_seed1  # whose critic the transfer attack lowers (null: left out)
blackbox_from: results/study/cat_seed1  # whose MAD the black-box family applies (null: family left out)
threads: null             # torch CPU threads (null: torch's default)
progress: true
audit:                    # torchrl_frm.audit.AuditConfig; the run's reward and scenario bank are its own
  eps: 0.05               # l_inf radius on the features
  scenes: 100             # the first n test scenes
  backend: batched        # batched | metadrive (the metadrive extra)
  families: [gradient, push, black-box, learned, faults]
  pgd_steps: 20           # the evaluation PGD
  pgd_restarts: 2
  pushes: 8               # fixed push directions, 45 degrees apart
  learned_frames: 200000  # the PA-AD adversary's training frames (about 10-15 min on 1 CPU thread)
  learned_seed: 0
  seed: 0
