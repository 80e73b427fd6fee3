# @package _global_
# The belief's most likely cell (argmax b_x, argmax b_y), heading, holding.
learner:
  key: ml_cell
