# @package _global_
# DQN on the continuous belief for the five methods x 3 seeds:
#   python -m dbelief.train -m +experiment=dqn_table hydra/launcher=local
#   python -m dbelief.report outputs/multirun/dqn_table
# Uses learner=dqn's defaults (6,000 episodes, QMDP demonstrations).
defaults:
  - override /learner: dqn

hydra:
  sweep:
    dir: outputs/multirun/dqn_table/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      filter: factored       # the filter axis: e.g. filter=factored,projected on the command line
      method: normal,bias_init,bias_combine,jeffrey,proposed
      seed: 0,1,2
