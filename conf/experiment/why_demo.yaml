# @package _global_
# Table I study, DQN on revised beliefs with QMDP or true-state demonstrations (lost or unused?). DQN on the revised beliefs, demonstrated
# by the belief's QMDP planner or by the fully observable optimal policy (learner.demo_rule).
#   python -m dbelief.train -m +experiment=why_demo hydra/launcher=local
defaults:
  - override /learner: dqn

hydra:
  sweep:
    dir: outputs/multirun/why_demo/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${learner.demo_rule}_seed${seed}
  sweeper:
    params:
      method: bias_combine,jeffrey,proposed
      learner.demo_rule: qmdp,true_state
      seed: 0,1,2
