# dbelief: one training run. `python -m dbelief.train filter=factored method=proposed learner=tabular`
defaults:
  - env: fetch
  - method: proposed
  - filter: factored
  - learner: tabular
  - override hydra/help: dbelief
  - _self_

seed: 0                  # seeds the training envs and the learner; evaluation uses disjoint seeds
device: cpu              # cpu | cuda
dtype: float32           # dtype of the beliefs
compile: false           # torch.compile the belief step (filter + revision); equal to eager up to rounding
output_dir: null         # null: Hydra's run dir (outputs/...); set it to run without Hydra
knowledge: map           # 'map': P(x|y) etc. from the map (model §4); or {P_y_given_x: [[...]], ...}
num_threads: 1           # torch intra-op threads; the step is many small ops, where 1 is fastest
fast_reset: true         # auto-reset only the done envs' rows (dbelief.rl.belief_env); false: TorchRL's plain TransformedEnv, the same rollouts

train:
  episodes: ${learner.train_episodes}  # training episodes (completed, all envs together); each learner's default, 0 for a planner
  num_envs: 256          # envs stepped together; the Q-update takes all of them at once
  log_interval: 500      # episodes between rows of metrics.csv
  checkpoint_interval: 5000  # episodes between checkpoints (one is also written at the start and the end)
  resume: null           # a run dir (or its checkpoint.pt) to continue exactly; a run dir that holds a checkpoint also resumes on its own
  episodes_per_session: null  # stop after this many episodes in this invocation (checkpoint, no evaluation); the same command continues
  max_env_steps: null    # end training after this many env steps (all envs together); null: train.episodes alone decides
  progress: true         # tqdm bar over episodes
  select:                # keep the greedy policy that does best on held-out episodes (docs/model.md §7g)
    every: null          # training episodes between validations (and one when training ends); null: evaluate the last policy
    episodes: 500        # validation episodes, the same ones each time (one batched pass)
    seed_offset: 2000003 # validation env seed = seed + seed_offset: neither a training nor an evaluation seed
    metric: auto         # what is maximized: auto (mean_discounted_return where the env discounts, else mean_return) | mean_return | success_rate | mean_discounted_return

checkpoint:
  replay: true           # DQN/DRQN: keep the agent's replay buffer (at its filled length) in checkpoint.pt, so a resume is the uninterrupted run; false: a small checkpoint, and a resumed run refills the buffer before it learns again

logger:                  # metrics.csv is every run's record; TorchRL's logger (torchrl.record.loggers) only mirrors it into <run dir>/logs
  backend: null          # null: metrics.csv alone | tensorboard | wandb (csv: the same as null, metrics.csv itself)
  project: dbelief       # wandb project
  mode: online           # wandb mode: online | offline

eval:
  episodes: 1000         # greedy episodes, each counted once
  num_envs: 1000         # one episode per env: the whole evaluation is one batched pass
  seed_offset: 1000003   # eval env seed = seed + seed_offset: disjoint from training seeds

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${filter.name}_${method.name}_${learner.name}${dbelief_run_tag:}_seed${seed}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${filter.name}_${method.name}_${learner.name}${dbelief_run_tag:}_seed${seed}
  job:
    chdir: false
