# The paper's Table I on Meta-World (DP3 protocol) and the URFlow study, in one resumable command
# (recipes/metaworld_table1.py; docs/evaluation.md):
#   python recipes/metaworld_table1.py                  # the cpu preset: what fits a 2-core machine
#   python recipes/metaworld_table1.py preset=paper     # the paper's sizes, for a machine with a GPU
#   python recipes/metaworld_table1.py 'stages=[core]'  # only the core (50 tasks, final checkpoint)
# Interrupted? Run the same command again: finished evaluations (results_dir) and training steps
# (work_dir checkpoints) are never recomputed.
defaults:
  - _self_
  - override hydra/job_logging: stdout

preset: cpu
seeds: [0]                 # training seeds (DP3: 3); every output names its seed
work_dir: outputs/metaworld_table1   # checkpoints and saved policies (large; not committed)
results_dir: results/metaworld       # per-(group, seed) JSON, summary.json, table.md, PNGs
demos_dir: null                      # the per-task demonstration cache (null: ~/.cache/sureflow_rl/demos, shared with train.py)
demos_per_task: 10
demos_max_steps: ${eval.max_steps}   # the demonstrations' episode limit
train_config_name: config            # the training config every policy starts from
train_overrides: []                  # extra hydra overrides of it, for every policy
groups: [easy, medium, hard, very_hard]   # the difficulty groups run (all four: Table I)
limit_tasks: null                    # an int: only the first N tasks of every group (smoke runs)

# Which parts run, in this order. core: one multi-task policy per group, all 50 tasks, final
# checkpoint, refinement on and off. The others need the core's policies (or train their own).
stages: [collect, core, renoise, tau, no_urflow, no_mgad, single_task]

eval:
  episodes: 20             # per task and setting (DP3: 20)
  max_steps: 200           # episode limit; success at any step
  num_envs: 4              # env copies stepped together (the policy runs batched over them)

analysis:
  renoise_groups: [easy, medium, hard, very_hard]   # refine_method=renoise vs Alg. 1 vs off
  tau_groups: [hard, very_hard]                     # tau x horizon (Fig. 4b, 4c analogues)
  taus: [0.6, 0.8]                                  # besides the default 0.9
  no_urflow_groups: [hard, very_hard]               # a model trained without the uncertainty loss
  no_mgad_groups: [hard]                            # s_min / s_max without MGAD (Fig. 4d)
  single_task_groups: [hard, very_hard]             # one policy per task, top-5 of periodic evals
  horizons: [25, 50, 75, 100, 125, 150, 175, 200]
  top_k: 5

presets:
  cpu:
    # trains at ~3.5 steps/s at batch 64 on 2 cores (docs/measurements.md)
    group_steps: {easy: 8000, medium: 6000, hard: 5000, very_hard: 5000}
    task_steps: 2000
    eval_every: 250        # single-task policies: 8 evaluations of 20 episodes (x2 settings)
    train:                 # overrides of the training config
      model.preset: cpu
      env.image_size: 64
      train.batch_size: 64
      train.ckpt_every: 250
      device: cpu
  paper:
    # the paper's sizes: ResNet-18 at 128 px, d 256, 5 layers, 70 Euler steps, AdamW 1e-4,
    # batch 256, ~300 epochs of the group's demonstrations (10 demos of ~100 steps per task)
    group_steps: {easy: 33000, medium: 13000, hard: 7000, very_hard: 6000}
    task_steps: 1500
    eval_every: 150
    train:
      model.preset: paper
      env.image_size: 128
      train.batch_size: 256
      train.ckpt_every: 500
      optim.lr: 1.0e-4
      device: auto
      train.amp: true

  tiny:
    # a smoke run of every stage in minutes (tests, limit_tasks=1): not a result
    group_steps: {easy: 4, medium: 4, hard: 4, very_hard: 4}
    task_steps: 4
    eval_every: 2
    train:
      model.preset: tiny
      env.image_size: 32
      train.batch_size: 8
      train.ckpt_every: 2
      train.log_every: 1
      optim.warmup_steps: 1
      device: cpu

hydra:
  run:
    dir: .
  output_subdir: null
