# Fit belief parameters from trajectories with the true state: `python -m dbelief.fit`.
# Same config groups as config.yaml (env, method, learner); the method defaults to `learned`
# (the proposed pipeline with a relaxed Jeffrey step), any other method can be fitted too.
defaults:
  - config
  - override method: learned
  - override filter: factored
  - override hydra/help: default   # config.yaml's help describes dbelief.train
  - _self_

fit:
  num_envs: 400          # recorded streams (envs stepped together); split into train/validation
  steps: 200             # steps recorded per stream (episodes follow one another in a stream)
  start: hall            # start distribution of the recorded episodes (as evaluation)
  seed: ${seed}          # seed of the recording envs and of the behaviour policy's random actions
  val_fraction: 0.25     # last streams validate (early stopping)
  data: null             # a trajectories.pt (as written by a fit run) to fit on instead of recording
  behaviour:
    policy: shortest_path  # shortest_path (on the true state) | checkpoint (a trained learner)
    checkpoint: null     # checkpoint.pt of `python -m dbelief.train`, for policy=checkpoint
    epsilon: 0.2         # probability of a uniformly random action instead
  loss: state            # state: NLL of the true x, y, l (needs a simulator) | observation: minus the
                         # predictive log-likelihood of each observation, log sum_c Z(o_t|c) q'_t(c)
                         # (model §3d); the recording's state is dropped before fitting
  knowledge_init: map    # map: start from the map's knowledge | uniform: none (every combination
                         # compatible, no walls known), so the map itself is learned
  projected:             # filter=projected (which learns its K(x, y, l), no revision); sweeps: filter.sweeps
    smoothing: 1.0e-3    # learnable K starts as (1 - s) K0 + s uniform over areas and "wall"
  observation:           # fit.loss=observation: how the *training* streams are recorded (the behaviour
                         # is fit.behaviour). Measured on belief_eval's held-out streams (true-state
                         # NLL, docs/observation_fit): from the hall with crashes ending the episode
                         # 0.451 (145 of 149 free cells visited), from any cell with crashes ending it
                         # 0.506, from any cell with crashes not ending it 0.524 (149 of 149 visited,
                         # but after a bump the robot sits still behind observations too noisy to tell
                         # that it did not move, so the walls are learned least). So the default is
                         # the hall, as for fit.loss=state; the keys stay for other domains.
    start: hall
    env:
      collision_ends_episode: true
  heldout:               # held-out streams scored with the true state (evaluation only, never fitted):
    num_envs: 500        # by default belief_eval's (same seed, size, start and env), so the figures
    steps: 200           # read against docs/belief_eval; num_envs: 0 skips the held-out score
    seed_offset: 1000003
    start: hall
    references: true     # also score the map's knowledge there: factored/normal and projected/map
  knowledge: map         # initial knowledge: map (model §4) | counts (co-occurrence of visited states)
  counts_weighting: visits  # for knowledge=counts: visits (every visit) | distinct (each state once)
  learn:
    revision: true       # beta, r (and threshold, temperature for a relaxed Jeffrey step)
    knowledge: true      # the knowledge matrices' row-softmax logits (hence the bias, Eq. 6)
    transitions: false   # the factored transition tensors' logits (model §3)
  window: 25             # truncated back-propagation through time: steps per optimizer update
  lr: 0.1                # Adam learning rate
  max_epochs: 30
  patience: 4            # stop after this many epochs without a validation improvement ...
  min_delta: 0.0005      # ... of at least this much (nats per step)
  prob_floor: 1.0e-12    # log-likelihoods use max(p, prob_floor)
  min_row_samples: 100   # knowledge comparison: rows with at least this many visited states
  progress: true

hydra:
  run:
    dir: outputs/fit/${now:%Y-%m-%d_%H-%M-%S}_${method.name}_seed${seed}
