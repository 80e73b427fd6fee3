# @package _global_
# The paper's 40 decays by 0.9, spread over the run's budget (train.episodes / 40 apart).
learner:
  alpha: 0.1
  alpha_decay: 0.9
  alpha_decay_count: 40
