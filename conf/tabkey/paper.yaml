# @package _global_
# The paper's key (model §7): belief digits quantized to 0.1, heading, holding.
learner:
  key: belief
  levels: 10
