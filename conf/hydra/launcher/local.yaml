# Local processes through joblib, one job per core: `python -m dbelief.train -m hydra/launcher=local ...`
defaults:
  - joblib

n_jobs: -1               # one job per core
backend: loky
