# Evaluation of a saved SUREFlow checkpoint (recipes/eval.py). See docs/evaluation.md.
#   python recipes/eval.py checkpoint=outputs/main                        # = train-time final eval
#   python recipes/eval.py checkpoint=outputs/main 'sweep.refine_tau=[0.6,0.8,0.9]' \
#       'sweep.horizon=[100,200,300]' out_dir=outputs/main/eval_tau_horizon  # paper analyses (a)-(c)
# Every null below means "what the checkpoint's training config says", so that a plain
# `eval.py checkpoint=X` reproduces the training run's final evaluation (same seeds -> same SR).
defaults:
  - _self_
  - override hydra/job_logging: stdout

checkpoint: ???         # a saved-policy dir, a ckpt_<step>.pt file, or a run / checkpoints dir (newest)
out_dir: null           # null: <run dir>/eval; gets results.json, results.csv, table.md, *.png
device: cpu             # cpu | cuda | auto
use_ema: true           # the EMA weights are what train.py evaluates
task_encoder: saved     # saved: a saved policy's instruction table | original: its frozen text encoder (new instructions)
num_threads: 0          # 0: torch default (set 1 on a shared CPU machine)

tasks: null             # null: the checkpoint's training tasks; or [task, ...]
group: null             # a Meta-World difficulty group (easy/medium/hard/very_hard/all) instead of tasks
seed: null              # null: the checkpoint's seed (the train-time final evaluation's seeds)
episodes: null          # rollouts per task; null: the checkpoint's eval.episodes_per_task
num_envs: null          # env copies per task; null: the checkpoint's eval.num_envs
parallel: null          # ParallelEnv (true) / SerialEnv (false); null: the checkpoint's
noise: null             # initial noise: random (z ~ N(0, I), seeded per episode) | deterministic
                        # (z = 0); null: the checkpoint's eval.noise
env_kwargs: {}          # merged into the checkpoint's env.kwargs (e.g. {suite: libero_object})
video: false
compile_velocity: false # torch.compile the velocity field (one graph; ~10 s once, ~1.5x faster steps on CPU)

sweep:                  # the evaluation grid: the product of all lists (null: the checkpoint's value)
  refine_tau: null      # refinement threshold(s) tau on the log-variance, e.g. [0.6, 0.8, 0.9]
  refine_steps: null    # URFlow refinement iterations K, e.g. [2, 3, 5]
  refine_method: null   # paper (Alg. 1 as written) | renoise (along the flow), e.g. [paper, renoise]
  flow_steps: null      # Euler steps, e.g. [10, 35, 70]
  replan_interval: null # e.g. [null, 5] (null inside the list: open-loop whole chunks)
  horizon: null         # max episode steps, e.g. [100, 200, 300]; null: the checkpoint's eval.max_steps
  perturbation: null    # LIBERO-PRO: [object, position, semantic, task, environment] -> env kwarg
  compare_refinement: true  # also run every (flow_steps, replan, horizon, perturbation) with refinement off

calibration:
  enabled: true         # log-variance head calibration on held-out demonstration chunks
  dataset_dir: null     # null: the checkpoint's dataset.dir (see the in_training_data caveat)
  holdout_episodes: 1   # the last N episodes (storage order) of every task are held out
  num_samples: 512      # chunks (all held-out steps when fewer)
  draws: 4              # (t, z) draws per chunk
  seed: 0
  bins: 10              # reliability-plot bins (equal count)

hydra:
  run:
    dir: .
  output_subdir: null
