# SUREFlow ablations (recipes/ablations.py): paper Table III (components) and Table IV (lambda_u, K).
#   python recipes/ablations.py                                              # full study, CPU main-job config
#   python recipes/ablations.py 'train_overrides=["env.tasks=[reach-v3]","train.steps=30","model.preset=tiny"]' \
#       'variants=[full,fcm]' 'lambda_u=[]' 'refine_steps=[2]' out_dir=/tmp/abl  # smoke
# train_overrides are hydra overrides of recipes/config.yaml (the training config), applied to every
# run before the variant's own switches; train_config_name picks another training config, e.g.
# configs/libero (see docs/evaluation.md).
defaults:
  - _self_
  - override hydra/job_logging: stdout

out_dir: outputs/ablations
train_config_name: config
train_overrides: []
# Table III rows (component switches, SUREFlowConfig use_fcm / use_mgad / use_urflow); also
# available: baseline (all three off)
variants: [fcm, mgad, urflow, fcm_mgad, mgad_urflow, fcm_urflow, full]
# Table IV: lambda_u of the full model (each value != the training config's loss.lambda_u is a
# new training run; the config's own value reuses the full model)
lambda_u: [0.001, 0.01, 0.05]
# Table IV: refinement iterations K, evaluation only (the full model is reused)
refine_steps: [2, 3, 5]
reuse: true             # skip training a run whose <out_dir>/<name>/results.json has the same config

hydra:
  run:
    dir: .
  output_subdir: null
