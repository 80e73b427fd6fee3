# Belief quality of every filter x method on the same held-out trajectories: `python -m dbelief.belief_eval`.
# Includes fit.yaml: with belief_eval.params=null the `learned` method is fitted first for each filter (fit.*),
# on recordings seeded by `seed`; the held-out recording is seeded by seed + seed_offset.
defaults:
  - fit
  - _self_

belief_eval:
  filters: [factored, projected, exact]  # model §3, §3b, §3c; exact is run with method normal only
  methods: [normal, bias_init, bias_combine, jeffrey, proposed, learned]
  num_envs: 500          # held-out streams (same behaviour policy as fit.behaviour)
  steps: 200             # steps per stream: 100,000 scored steps in all
  seed_offset: 1000003   # held-out seed = seed + seed_offset, disjoint from the fit's
  params: null           # params.pt for `learned`; null: fit it first into <run dir>/fit (projected: its K)
  observation_fit: true  # also a row for the projected filter with K fitted from observations alone, from uniform K
  bins: 10               # confidence bins of the ECE and the reliability diagram
  revision:              # set: replaces this value in every method whose revision has it (the
    beta: null           # bias's weight, Eq. 7; e.g. a sweep `-m belief_eval.revision.beta=0.01,0.1,0.5`)
    r: null              # the power mean's exponent, Eq. 7; null: each method's own value

fit:
  heldout:
    num_envs: 0          # the fit of `learned` skips its own held-out score: belief_eval scores every method

hydra:
  run:
    dir: outputs/belief_eval/${now:%Y-%m-%d_%H-%M-%S}_seed${seed}
  sweep:                 # `-m`: one run dir per job, the swept values in .hydra/config.yaml
    dir: outputs/multirun/belief_eval/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_seed${seed}
