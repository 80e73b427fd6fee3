# @package _global_
# Table I study, optimistic initial values (is it the exploration?). Tabular Q-learning with
# every unseen (key, action) worth 100 (above the best return, about 81), so that the greedy
# policy tries what it has not tried, for the paper's key and the true-state key, with the
# paper's alpha schedule and a constant alpha; method=normal (docs/why_table1/report.md):
#   python -m dbelief.train -m +experiment=why_explore hydra/launcher=local
defaults:
  - override /learner: tabular
  - override /method: normal

learner:
  q_init: 100.0

hydra:
  sweep:
    dir: outputs/multirun/why_explore/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${learner.key}_a${learner.alpha_decay}_q${learner.q_init}_seed${seed}
  sweeper:
    params:
      +tabular_key: paper,true_state
      +alpha: paper,constant
      seed: 0,1,2
