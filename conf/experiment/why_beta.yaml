# @package _global_
# Table I study, QMDP over beta and r for the three revision methods (the revision's strength). QMDP (no training) on the three revision methods over
# beta and r; the seed only changes the evaluation episodes.
#   python -m dbelief.train -m +experiment=why_beta hydra/launcher=local
defaults:
  - override /learner: qmdp

hydra:
  sweep:
    dir: outputs/multirun/why_beta/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_b${method.revision.beta}_r${method.revision.r}_seed${seed}
  sweeper:
    params:
      method: bias_combine,jeffrey,proposed
      method.revision.beta: 0.01,0.05,0.1,0.25,0.5
      method.revision.r: 1.0,0.0
      seed: 0,1,2
