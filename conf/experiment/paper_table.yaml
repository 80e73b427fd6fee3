# @package _global_
# The paper's Table I comparison: the five methods x 5 seeds, tabular Q-learning at the paper's
# settings (model §7). Run as a multirun:
#   python -m dbelief.train -m +experiment=paper_table hydra/launcher=joblib
#   python -m dbelief.report outputs/multirun/paper_table
defaults:
  - override /learner: tabular

hydra:
  sweep:
    dir: outputs/multirun/paper_table/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      filter: factored       # the filter axis: e.g. filter=factored,projected on the command line
      method: normal,bias_init,bias_combine,jeffrey,proposed
      seed: 0,1,2,3,4
