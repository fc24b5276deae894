# What the predicted uncertainty is good for: act on it (refinement, gated execution, best of N)
# or warn with it (failure warning), against the controls that separate it from re-planning more
# often or sampling more (recipes/urflow_study.py; results/README.md, "The URFlow study"):
#   python recipes/urflow_study.py                                   # Meta-World hard + very hard
#   .venv-libero/bin/python recipes/urflow_study.py benchmark=libero  # LIBERO-Spatial
# Interrupted? Run the same command again: finished evaluations are never recomputed, the
# policies are trained once (in work_dir, shared with the benchmark's own recipe).
defaults:
  - _self_
  - override hydra/job_logging: stdout

benchmark: metaworld        # metaworld | libero (benchmarks.<name>)
seed: 0                     # the training seed of the policies
results_dir: results/urflow # <benchmark>/: records, tuning, choices.json, summary.json, table.md, PNGs
work_dir: null              # the policies' checkpoints; null: <cache>/runs/<protocol> (SUREFLOW_CACHE_DIR)
limit_tasks: null           # an int: the first N tasks of every group (smoke runs)
protocol_overrides: []      # hydra overrides of the protocol's config (e.g. preset=tiny: smoke runs)

# Which parts run, in this order:
#   train:    the benchmark's policies (its own recipe's protocol and preset), unless trained
#   tune:     the gates' thresholds, on held-out episodes (never the evaluation seeds)
#   evaluate: every setting on the same evaluation episodes as "off"
#   cost:     milliseconds per planning call of every setting, measured side by side
stages: [train, tune, evaluate, cost]

episodes: 20                # per task and setting (the evaluation episodes)
candidates: 8               # N of best-of-N and of the spread

# The settings, fixed before the runs (sureflow_rl.evaluation.urflow_study.StudySetting)
settings:
  "off": {}                                               # one chunk per call, executed whole
  first_of_n: {candidates: "${candidates}"}              # N drawn, the first executed: off, batched
  paper: {refine: true}                                   # Alg. 1 as written (tau 0.9, K 3)
  authors_s0: {refine: true, logvar_head: authors, head_seed: 0}   # the authors' untrained head
  authors_s1: {refine: true, logvar_head: authors, head_seed: 1}
  authors_s2: {refine: true, logvar_head: authors, head_seed: 2}
  gate_logvar: {gate: logvar}                             # execute up to the first uncertain step
  gate_spread: {gate: spread, candidates: "${candidates}"}
  fixed_logvar: {matched_to: gate_logvar}                 # fixed horizon, same planning calls
  fixed_spread: {matched_to: gate_spread}
  best_lowest_logvar: {candidates: "${candidates}", selection: lowest_logvar}
  best_closest_to_mean: {candidates: "${candidates}", selection: closest_to_mean}

# Each setting against the control that separates its use of the uncertainty from re-planning
# more often (a gate vs the fixed horizon with its planning calls) or from sampling more (best of
# N vs the candidate closest to the candidates' mean), paired; Holm over these comparisons
controls:
  gate_logvar: fixed_logvar
  gate_spread: fixed_spread
  best_lowest_logvar: best_closest_to_mean

tune:
  episodes: 10              # held-out episodes per task (Meta-World: episode seeds of another base)
  eval_seed: 1000           # their seed base (the evaluation's is the training seed)
  quantiles: [0.5, 0.8, 0.95]   # the grid: these quantiles of the held-out per-call scores
  reference: first_of_n     # the held-out run the grid's scores come from (it records both)

warning:
  reference: first_of_n     # the setting whose episodes are scored (head and spread on the same episodes)
  scores: [logvar_mean, spread, above_tau]   # per planning call (above_tau: the refinement rate)
  ks: [1, 3]                # mean over the first k calls (episodes still running at call k)
  calls_at: [0, 2, 5]       # the score at call j (episodes still running then)
  false_alarm: 0.1          # the warning threshold flags at most this fraction of successes
  n_boot: 2000

# the records of the Table I / LIBERO runs: the failure warning of their refinement rate
earlier_records: [results/metaworld, results/libero]

cost:
  repeats: 20               # timed planning calls per setting (rounds rotate the order)
  batch: 4                  # rows per call (the evaluation's env copies)

benchmarks:
  metaworld:
    protocol: metaworld_table1          # the recipe whose protocol and preset train the policies
    groups: [hard, very_hard]
    settings: null                      # null: every setting above
    tune_reference: null                # null: tune.reference
    quantiles: null                     # null: tune.quantiles
    warning_reference: null             # null: warning.reference
  libero:
    protocol: libero_suite
    groups: [libero_spatial]
    # off, paper and at most the three settings that did best on Meta-World, fixed after the
    # Meta-World runs and before any LIBERO evaluation: the head gate (+3.2 points there) with
    # its matched fixed horizon. Best of N by the head (+1.4, +1.8 against its control) was cut
    # when the held-out runs showed the gate at q0.5 costs 2.4x off per episode (98 planning
    # calls): with it the study would exceed its 10 h budget (Meta-World 4.9 h, the LIBERO policy
    # 0.5 h and its held-out reference 0.3 h leave 4.3 h)
    settings: ["off", paper, gate_logvar, fixed_logvar]
    tune_reference: "off"       # the gate's held-out scores from off (it records the head's)
    quantiles: [0.8, 0.95]      # the budget again: q0.5 re-plans every 1.7 steps (296 s per task)
    warning_reference: "off"    # the warning on off's episodes (head and refinement rate)

hydra:
  run:
    dir: .
  output_subdir: null
