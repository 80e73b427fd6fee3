# The QMDP planner: value iteration on the fully observable MDP of the env's model,
# then argmax_a sum_n b(n) Q(a, c, n) over its hidden states n. No training: it goes straight to evaluation.
_target_: dbelief.rl.learners.QMDPPlanner
name: qmdp
train_episodes: 0        # default of train.episodes: nothing to learn
rule: qmdp               # qmdp: argmax_a sum_n b(n) Q(a, c, n); mls: Q of the most likely hidden state; true_state: Q of the true hidden state (fully observable optimum)
horizon: null            # planning horizon; null: the env's max_steps
attributes: null         # the marginals whose product weighs the hidden states (factored beliefs); null: all the model's; [x, y]: dbelief 0.1's fetch planner (b_l unused)
tie_break: random        # among actions tied at the best value: random | information (the one whose observation tells most about the state)
