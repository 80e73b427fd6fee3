# @package _global_
# Table I study, training from any free cell (is it the start?). Training from any free cell (evaluation still starts in the hall).
#   python -m dbelief.train -m +experiment=why_start hydra/launcher=local
defaults:
  - override /learner: tabular

env:
  start: any

hydra:
  sweep:
    dir: outputs/multirun/why_start/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      method: normal,bias_init,bias_combine,jeffrey,proposed
      seed: 0,1,2
