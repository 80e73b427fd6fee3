# @package _global_
# The paper's key, belief digits of 0.1 with heading and holding (used as +tabular_key=NAME; model §7).
learner:
  key: belief
  levels: 10
