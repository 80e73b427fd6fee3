# @package _global_
# Belief digits quantized to 0.5 (floor(2 b + 0.5)).
learner:
  key: belief
  levels: 2
