# @package _global_
# Table I study, budgets and alpha schedules (is it the budget or the schedule?). The paper's key
# (normal, proposed) at 20,000 / 100,000 / 200,000 episodes with three alpha schedules, and the
# same for the true-state key with `method=normal` only: the belief does not enter that key, so
# every method gives the same run (docs/why_table1/report.md):
#   python -m dbelief.train -m +experiment=why_budget hydra/launcher=local
#   python -m dbelief.train -m +experiment=why_budget hydra/launcher=local +tabular_key=true_state method=normal
# The 100,000- and 200,000-episode cells take about 3 and 6 minutes each on one core: with
# `train.episodes=200000,100000 seed=0` they run with one seed.
defaults:
  - override /learner: tabular

hydra:
  sweep:
    dir: outputs/multirun/why_budget/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${learner.key}_${train.episodes}_a${learner.alpha_decay}_${learner.alpha_decay_count}_seed${seed}
  sweeper:
    params:
      +tabular_key: paper
      +alpha: paper,stretched,constant
      train.episodes: 20000,100000,200000
      method: normal,proposed
      seed: 0,1,2
