# `python -m dbelief.train --help` (selected in config.yaml). The group listing is read from the
# option files' leading comments by dbelief.runtime.confhelp, so it lists what conf/ holds.
app_name: dbelief.${hydra.job.name}

header: |
  python -m ${hydra.help.app_name} [GROUP=OPTION ...] [KEY=VALUE ...] [-m]

  Trains one learner on the fetch task with one belief method, evaluates it greedily on
  seeds disjoint from training, and writes the run dir (config.yaml, metrics.csv,
  checkpoint.pt, eval.json, timing.json, train.log) under outputs/runs/ (or output_dir=DIR).
  -m runs a sweep over comma-separated values (e.g. method=normal,proposed seed=0,1,2).

footer: |
  Every key with its default: --cfg job (one group's: --cfg job --package method). Examples:
    python -m ${hydra.help.app_name} method=normal learner=dqn seed=1
    python -m ${hydra.help.app_name} train.resume=outputs/runs/RUN   # continue a stopped run
    python -m ${hydra.help.app_name} -m +experiment=paper_table hydra/launcher=local
  Hydra's own options: --hydra-help

template: |
  ${hydra.help.header}
  == Config groups (GROUP=OPTION; +experiment=NAME adds a preset) ==
  ${dbelief_groups:}

  ${hydra.help.footer}
