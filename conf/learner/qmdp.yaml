# The QMDP planner: value iteration on the fully observable MDP of the env's map,
# then argmax_a sum_cell b(cell) Q(cell, d, h, a). No training: it goes straight to evaluation.
_target_: dbelief.rl.learners.QMDPPlanner
name: qmdp
train_episodes: 0        # default of train.episodes: nothing to learn
rule: qmdp               # qmdp: argmax_a sum_cell b(cell) Q(cell, d, h, a); mls: Q of the most likely cell; true_state: Q of the true cell (fully observable optimum)
env: ${env}              # the map, max_steps, move_success and collision rule it plans on
