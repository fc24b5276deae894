# @package _global_
# Meta-World under the DP3 protocol (paper Table I): 10 scripted demonstrations per task, 20
# evaluation episodes per task, success rates per task and per difficulty group.
#   python recipes/train.py --config-name configs/metaworld_dp3 env.group=easy
#   python recipes/train.py --config-name configs/metaworld_dp3 env.group=all out_dir=outputs/mw_all
# env.group: easy | medium | hard | very_hard | all (sureflow_rl.envs.METAWORLD_GROUPS); results.json
# ("groups") and `recipes/eval.py checkpoint=<out_dir>` (table.md) give the per-group table.
defaults:
  - /config
  - _self_

out_dir: outputs/metaworld_dp3_${env.group}
env:
  simulator: metaworld
  group: all
  tasks: []             # ignored when env.group is set
  image_size: 64
  max_episode_steps: 200
dataset:
  source: scripted
  demos_per_task: 10
  dir: null                 # the user demonstration cache (keyed per task and request)
eval:
  episodes_per_task: 20
  compare_refinement: true
train:
  steps: 20000          # more tasks than the main job (5 tasks, 1500 steps): train longer
