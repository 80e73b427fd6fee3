# DRQN: a recurrent Q-network on sequences, from TorchRL's parts; see dbelief/rl/learners/drqn.py
# and docs/model.md §7c. Its input is the filter's belief, or with filter=none the raw observations.
# Measured at these defaults (seed 0, train.num_envs=64, 2-core CPU): filter=projected
# method=normal 50.8 % success, return 4.44; filter=none 0 %, return -20.78. With
# train.episodes=6000 transitions_per_update=32: projected 25.1 %; filter=none with 6000 and 16: 6.0 %.
_target_: dbelief.rl.learners.DRQNLearner
name: drqn
train_episodes: 3000     # default of train.episodes for this learner
cell: gru                # gru (GRUModule) | lstm (LSTMModule)
hidden_size: 64          # the recurrent state's width
input_hidden: [64]       # MLP widths between the input features and the cell ([]: none)
head_hidden: [64]        # MLP widths from the cell's output to the Q-values
seq_len: 16              # steps of each sampled slice that the loss is taken on
burn_in: 0               # steps before them that only refresh the stored hidden state (< seq_len)
batch_size: 32           # slices per update (of burn_in + seq_len steps each)
buffer_size: 100000      # replay capacity (transitions)
learning_starts: 2000    # transitions stored before the first update
transitions_per_update: 64  # one gradient step per 64 stored transitions (one per step of 64 envs): 8 sampled steps per stored one
lr: 1.0e-3               # Adam learning rate
gamma: 0.99              # TD discount
double_dqn: true         # online net picks the target's action
loss_function: smooth_l1 # l2 | l1 | smooth_l1
tau: 0.005               # SoftUpdate of the target network, per update
grad_clip: 10.0          # max gradient norm; null: none
epsilon_start: 0.2       # ε-greedy (the learner's own generator): linear from epsilon_start ...
epsilon_end: 0.01        # ... to epsilon_end ...
epsilon_fraction: 0.5    # ... over this fraction of the training episodes
demo_episodes: 1000      # first training episodes played by the QMDP planner (DQfD-style, kept in their own buffer)
# The demonstrator: qmdp (belief-weighted Q) | mls | true_state. With filter=none the network
# reads no belief, and a qmdp/mls demonstrator plans on a factored belief (under the run's
# method) that the env computes for it alone: its actions depend on the observation history
# only, which the recurrent network can learn; true_state teaches actions that history does not determine.
demo_rule: qmdp
demo_tie_break: random   # the demonstrator among tied actions: random | information (learner=qmdp's tie_break)
demo_ratio: 0.25         # least share of each batch's slices drawn from the demonstrations
demo_margin: 0.8         # DQfD large-margin loss on demonstrated steps; 0: off
demo_margin_over: shown   # the margin is over: shown (the action the demonstrator took, DQfD) | best (every action tied at its best)
demo_loss_weight: 1.0    # its weight next to the TD loss
horizon: null            # the demonstrator's planning horizon; null: the env's max_steps
demo_attributes: null    # the demonstrator's belief product; null: all the model's
train_belief: false      # true: the TD loss also trains the env's belief (filter=projected: its K; a revision's beta, r), as for DQN (docs/model.md §7d)
belief_window: 2         # steps of the belief recursion before each step's belief that the TD gradient flows through
