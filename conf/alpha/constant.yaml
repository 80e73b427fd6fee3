# @package _global_
# A constant alpha = 0.1.
learner:
  alpha: 0.1
  alpha_decay: 1.0
  alpha_decay_count: null
