# @package _global_
# The true (x, y, d, h): the fully observable upper bound of tabular Q-learning.
learner:
  key: true_state
