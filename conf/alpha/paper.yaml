# @package _global_
# The paper's schedule, 0.1 times 0.9 every 500 episodes (used as +alpha=NAME, like every alpha option).
learner:
  alpha: 0.1
  alpha_decay: 0.9
  alpha_decay_every: 500
  alpha_decay_count: null
