# Evaluate the scripted expert (recipes/evaluate_expert.py), e.g.
#   python recipes/evaluate_expert.py env.tasks=[reach-v3,assembly-v3] episodes_per_task=10 num_envs=2
defaults:
  - _self_
  - override hydra/job_logging: stdout

env:
  simulator: metaworld
  tasks: [reach-v3]
  pixels: false
  image_size: 64
  kwargs: {}
policy: expert              # expert | random (a baseline)
episodes_per_task: 10
seed: 0
num_envs: 1
parallel: true
mp_start_method: null       # null: spawn; fork starts ~50x faster (state-only envs only: deadlocked with pixels)
max_steps: null             # null: the env's episode limit
stop_on_success: true
video_dir: null
json: null                  # write the result there
step_timeout: 300

hydra:
  run:
    dir: .
  output_subdir: null
