# @package _global_
# Optuna search over the revision's beta, r and threshold; the objective is the success rate
# that dbelief.cli.train returns. In-memory storage (the plugin's RDB storage breaks with SQLAlchemy 2).
#   python -m dbelief.train -m +experiment=optuna_revision
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe
  - override /method: proposed

hydra:
  sweep:
    dir: outputs/multirun/optuna_revision/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    direction: maximize
    study_name: revision
    storage: null
    n_trials: 20
    n_jobs: 1
    sampler:
      seed: ${seed}
    params:
      method.revision.beta: interval(0.05, 0.95)
      method.revision.r: interval(-2.0, 3.0)
      method.revision.threshold: interval(0.0, 0.5)
