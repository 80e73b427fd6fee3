# dbelief: one training run. `python -m dbelief.train method=proposed learner=tabular`
defaults:
  - env: fetch
  - method: proposed
  - learner: tabular
  - _self_

seed: 0                  # seeds the training envs and the learner; evaluation uses disjoint seeds
device: cpu              # cpu | cuda
dtype: float32           # dtype of the beliefs
output_dir: null         # null: Hydra's run dir (outputs/...); set it to run without Hydra
num_threads: 1           # torch intra-op threads; the step is many small ops, where 1 is fastest

train:
  episodes: ${learner.train_episodes}  # training episodes (completed, all envs together); each learner's default, 0 for a planner
  num_envs: 64           # envs stepped together; the Q-update takes all of them at once
  log_interval: 500      # episodes between rows of metrics.csv
  checkpoint_interval: 5000  # episodes between checkpoints (one is always written at the end)
  progress: true         # tqdm bar over episodes

eval:
  episodes: 1000         # greedy episodes, each counted once
  num_envs: 200
  seed_offset: 1000003   # eval env seed = seed + seed_offset: disjoint from training seeds

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${method.name}_${learner.name}_seed${seed}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${learner.name}_seed${seed}
  job:
    chdir: false
