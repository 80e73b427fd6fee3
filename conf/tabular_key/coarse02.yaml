# @package _global_
# Belief digits quantized to 0.2 (floor(5 b + 0.5)).
learner:
  key: belief
  levels: 5
