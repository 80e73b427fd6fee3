# DQN on the continuous belief from TorchRL's parts; see dbelief/rl/learners/dqn.py.
_target_: dbelief.rl.learners.DQNLearner
name: dqn
train_episodes: 6000     # default of train.episodes for this learner
hidden: [128, 128]       # MLP hidden widths
outer_input: false       # true: the MLP reads b_x (outer) b_y, the cell belief, instead of b_x, b_y
log_input: false         # true: the MLP also reads log(max(b, 1e-6)) / log(1e6) of every belief entry (a known-absent value far from an unlikely one)
lr: 1.0e-3               # Adam learning rate
gamma: 0.99              # TD discount
batch_size: 256          # replay batch
buffer_size: 200000      # replay capacity (transitions)
learning_starts: 2000    # transitions stored before the first update
transitions_per_update: 16  # one gradient step per 16 stored transitions (4 per step of 64 envs), whatever train.num_envs
n_step: 1               # steps of reward in each TD target (TorchRL's MultiStepTransform; docs/model.md §7f); 1: TD(0)
double_dqn: true         # online net picks the target's action
loss_function: smooth_l1 # l2 | l1 | smooth_l1
target_update: soft      # soft (Polyak, tau per update) | hard (copy every hard_update_interval updates)
tau: 0.005
hard_update_interval: 1000
grad_clip: 10.0          # max gradient norm; null: none
epsilon_start: 0.2       # EGreedyModule: linear from epsilon_start ...
epsilon_end: 0.01        # ... to epsilon_end ...
epsilon_fraction: 0.5    # ... over this fraction of the training episodes
demo_episodes: 1000       # first training episodes played by the QMDP planner (DQfD-style buffer seed)
demo_rule: qmdp          # the demonstrator: qmdp (belief-weighted Q) | mls (Q of the most likely hidden state) | true_state (acts on the true state)
demo_tie_break: random   # the demonstrator among tied actions: random | information (learner=qmdp's tie_break)
demo_ratio: 0.25         # least share of each batch drawn from the kept demonstrations
demo_margin: 0.8         # DQfD large-margin loss on demonstrated transitions; 0: off
demo_margin_over: shown   # the margin is over: shown (the action the demonstrator took, DQfD) | best (every action tied at its best)
demo_loss_weight: 1.0    # its weight next to the TD loss
horizon: null            # the demonstrator's planning horizon; null: the env's max_steps
demo_attributes: null    # the demonstrator's belief product (learner=qmdp's attributes); null: all the model's; [x, y]: dbelief 0.1's fetch planner
train_belief: false      # true: the TD loss also trains the env's belief (filter=projected: its K; a revision's beta, r), through belief_window steps of the recursion (docs/model.md §7d)
belief_window: 2         # steps of the belief recursion before b_t that the TD gradient flows through
self_loop_backup: false  # true: act on values where an action that leaves the context and belief unchanged is worth its expected reward + gamma V(b) (docs/model.md §7e), in training and evaluation; greedy: only where the policy acts greedily (evaluation, train.select); needs gamma < 1
self_loop_tol: 0.01      # how far (max-norm) a marginal may move for an action to count as such a self-loop
self_loop_target: false   # true (with self_loop_backup): the TD loss reads the backed-up values too, its prediction and its target (docs/model.md §7e)
