# @package _global_
# Table I study, belief NLL over beta and r for the three revision methods (the revision's
# strength, beside why_beta's QMDP runs). A preset of dbelief.belief_eval, not of dbelief.train:
#   python -m dbelief.belief_eval -m +experiment=why_beta_nll hydra/launcher=local
#   python -m dbelief.report outputs/multirun/why_beta_nll/<stamp> --against belief_eval.revision.beta
belief_eval:
  filters: [factored]
  methods: [normal, bias_combine, jeffrey, proposed]
  observation_fit: false

hydra:
  sweep:
    dir: outputs/multirun/why_beta_nll/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_b${belief_eval.revision.beta}_r${belief_eval.revision.r}_seed${seed}
  sweeper:
    params:
      belief_eval.revision.beta: 0.01,0.05,0.1,0.25,0.5
      belief_eval.revision.r: 1.0,0.0
      seed: 0,1,2
