# The main job trained on its scripted demonstrations and on the same demonstrations after a round
# trip through a LeRobot v3.0 dataset (recipes/lerobot_parity.py; docs/data.md):
#   python recipes/lerobot_parity.py                    # the main job's config (5 tasks, 1500 steps)
#   python recipes/lerobot_parity.py 'train_overrides=["env.tasks=[reach-v3]","train.steps=20","model.preset=tiny","eval.episodes_per_task=2"]' work_dir=/tmp/parity results_dir=/tmp/parity/results   # smoke
# Interrupted? Run the same command again: a finished arm is reused, an unfinished one resumes from
# its newest checkpoint.
defaults:
  - _self_
  - override hydra/job_logging: stdout

train_config_name: config       # the training config both arms start from (recipes/config.yaml)
train_overrides: []             # hydra overrides of it, for both arms
# Fixed threads: training is then bitwise-reproducible, so the arms differ only by their data.
num_threads: 2
work_dir: null                  # the export, the import and both run directories;
                                # null: ~/.cache/sureflow_rl/runs/lerobot_parity
results_dir: results/lerobot_parity   # summary.json, table.md, PNGs (committed)
tolerance: 0.1                  # the largest |difference| of the success rates taken as parity

hydra:
  run:
    dir: .
  output_subdir: null
