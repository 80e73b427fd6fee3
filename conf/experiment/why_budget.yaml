# @package _global_
# Table I study, budgets and alpha schedules (is it the budget or the schedule?). The paper's key and the true-state key at
# 20,000 / 100,000 / 200,000 episodes with three alpha schedules (docs/why_table1/report.md):
#   python -m dbelief.train -m +experiment=why_budget hydra/launcher=local
# (the 200,000-episode cells alone take hours on 2 cores: run them with seed=0 if time is short)
defaults:
  - override /learner: tabular

hydra:
  sweep:
    dir: outputs/multirun/why_budget/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${learner.key}_${train.episodes}_a${learner.alpha_decay}_${learner.alpha_decay_count}_seed${seed}
  sweeper:
    params:
      +tabkey: paper,true_state
      +alpha: paper,stretched,constant
      train.episodes: 20000,100000,200000
      method: normal,proposed
      seed: 0,1,2
