# Tabular Q-learning on quantized beliefs (model §7).
_target_: dbelief.rl.learners.TabularQLearner
name: tabular
train_episodes: 20000    # default of train.episodes for this learner
alpha: 0.1               # learning rate
alpha_decay: 0.9         # alpha is multiplied by this ...
alpha_decay_every: 500   # ... every this many training episodes
alpha_decay_count: null  # set: decay this many times spread over train.episodes (replaces alpha_decay_every)
gamma: 1.0               # discount
epsilon_start: 1.0       # epsilon-greedy: linear from epsilon_start ...
epsilon_end: 0.05        # ... to epsilon_end ...
epsilon_fraction: 0.5    # ... over this fraction of the training episodes
levels: 10               # key: floor(levels * b + 0.5) per belief entry (0.1 steps; 5: 0.2, 2: 0.5)
q_init: null             # Q of an unseen (key, action): null is 0 (the paper's); e.g. 100, optimistic, makes the learner try what it has not tried
key: belief              # belief (the paper's: the quantized beliefs, then the context attributes) | true_state (x, y and the context: the fully observable bound) | ml_cell (argmax b_x, argmax b_y and the context); the last two need attributes x and y (the fetch grid's)
