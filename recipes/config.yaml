# SUREFlow offline imitation training + evaluation (the main job).
# `python recipes/train.py` with no arguments runs the CPU main job: Meta-World, 5 tasks,
# 10 scripted demonstrations per task (generated locally, cached), image + proprio policy,
# 20 evaluation episodes per task with URFlow refinement on and off on the same seeds.
seed: 0
out_dir: outputs/main
device: auto            # auto | cpu | cuda | cuda:N
resume: false           # continue from the newest valid checkpoint in ${out_dir}/checkpoints
state_only: false       # true: no cameras; the policy reads the full simulator state

env:
  simulator: metaworld
  tasks: [button-press-v3, drawer-open-v3, plate-slide-v3, door-open-v3, coffee-push-v3]
  group: null           # a difficulty group (easy/medium/hard/very_hard/all) instead of tasks
  image_size: 64
  max_episode_steps: 200
  kwargs: {}

dataset:
  source: scripted      # scripted | hdf5 | dir | lerobot
  demos_per_task: 10
  # source=scripted: the per-task demonstration cache (<dir>/<simulator>/<task>/<request>/), shared
  # by every task list and request; null: the user cache, ~/.cache/sureflow_rl/demos
  # ($SUREFLOW_CACHE_DIR/demos), shared by every checkout. source=hdf5 / dir: a dataset
  # directory of its own (required). source=lerobot: the LeRobot v3.0 dataset directory
  dir: null
  hdf5_dir: null        # for source=hdf5: a directory of LIBERO/robomimic *.hdf5 files
  import_dir: null      # for source=lerobot: where it is imported once; null: the user cache
  lerobot_key_map: null # for source=lerobot: {column: key}, e.g. {observation.images.top:
                        # [observation, image]}; null: every column, by LeRobot's names
  num_envs: 2
  task_workers: 1       # tasks collected at once, a process and core each (LIBERO's expert: 1 env)
  stop_after_success: 10
  env_kwargs: {}        # make_env options of the demonstration envs, over env.kwargs (cache key)
  in_memory: true

model:
  preset: cpu           # cpu | paper | tiny
  task_encoder: learned # learned | minilm | clip | precomputed
  task_encoder_kwargs: {}
  overrides: {}         # any SUREFlowConfig field, e.g. {use_fcm: false, chunk: 8}

loss:
  lambda_u: 0.001
  warmup_steps: 0
  ramp_steps: 0

optim:
  lr: 1.0e-3
  betas: [0.9, 0.95]
  weight_decay: 0.05
  schedule: cosine      # cosine | tri_stage | constant
  warmup_steps: 100
  grad_clip: 1.0

train:
  steps: 1500
  batch_size: 64
  ema_decay: 0.995
  log_every: 50
  eval_every: 0         # 0: evaluate only at the end
  ckpt_every: 500
  keep_checkpoints: 2
  compile: false        # torch.compile the update step (CUDA recommended)
  amp: false            # bf16 autocast on CUDA
  num_threads: auto     # auto: adaptive (fastest measured count; keeps speed beside other busy
                        # processes); 0: torch default; N: fixed (bitwise-reproducible runs)
  distributed: auto     # auto: DDP when launched with torchrun (WORLD_SIZE > 1); true | false

eval:
  episodes_per_task: 20
  num_envs: 4           # env copies stepped together; the policy runs batched over them
  parallel: false       # SerialEnv (in-process): on 2 cores worker processes cost more than they save
  max_steps: ${env.max_episode_steps}
  replan_interval: null # null: execute whole chunks open loop
  noise: random         # initial noise: random (z ~ N(0, I) as in the paper, seeded per episode)
                        # | deterministic (z = 0)
  enabled: true         # false: train and write the policy only, no final evaluation
  compare_refinement: true
  video: false
  compile_velocity: false # torch.compile the velocity field for evaluation (SUREFlowActor.compile_velocity)

logger:
  backend: csv          # csv | tensorboard | wandb | ""
  project: sureflow_rl

hydra:
  run:
    dir: ${out_dir}
  output_subdir: .hydra
  job:
    chdir: false
