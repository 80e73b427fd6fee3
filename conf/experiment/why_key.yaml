# @package _global_
# Table I study, tabular Q-learning at the paper's settings with other keys (is it the key?).
# Tabular Q-learning at the paper's settings with other keys (docs/why_table1/report.md):
#   python -m dbelief.train -m +experiment=why_key hydra/launcher=local
defaults:
  - override /learner: tabular

hydra:
  sweep:
    dir: outputs/multirun/why_key/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${learner.key}_l${learner.levels}_seed${seed}
  sweeper:
    params:
      +tabular_key: paper,coarse02,coarse05,true_state,ml_cell
      method: normal,proposed
      seed: 0,1,2
