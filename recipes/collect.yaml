# Scripted-expert demonstration collection (recipes/collect.py). Every field can be overridden on the
# command line, e.g.
#   python recipes/collect.py env.simulator=metaworld env.tasks=[reach-v3,push-v3] demos_per_task=10 out_dir=/tmp/demos
#   python recipes/collect.py env.simulator=robosuite env.tasks=[Lift] demos_per_task=10 env.max_episode_steps=200
#   python recipes/collect.py env.simulator=dm_control env.tasks=[cartpole-swingup] policy=random \
#       require_success=false stop_after_success=null env.max_episode_steps=200   # no dm_control expert
defaults:
  - _self_
  - override hydra/job_logging: stdout

env:
  simulator: metaworld
  tasks: [reach-v3]
  pixels: true
  image_size: 64
  max_episode_steps: null   # null: the env's default (Meta-World 500)
  kwargs: {}                # extra make_env options (camera=..., wrist_camera=..., ...)
demos_per_task: 10
out_dir: null               # the per-task cache root (<out_dir>/<simulator>/<task>/<request>/); null: ~/.cache/sureflow_rl/demos
seed: 0
num_envs: 1
parallel: true              # ParallelEnv (true) or SerialEnv (false) when num_envs > 1
mp_start_method: null       # null: torchrl default (spawn); fork starts workers much faster (state-only envs: it deadlocked with pixels=true)
policy: expert              # expert (Meta-World, robosuite Lift/Stack) | random
require_success: true       # keep only successful episodes (false for policy=random / dm_control)
stop_after_success: 10      # end an episode this many steps after its first success (null: never)
max_attempts_factor: 3
overwrite: false            # true: recollect the requested tasks even when they are cached
export_dir: null            # a directory: also write the multi-task dataset of env.tasks there
lerobot_dir: null           # a directory: also write it as a LeRobot v3.0 dataset (mp4 videos)
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
