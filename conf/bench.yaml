# python -m dbelief.bench [bench.quick=true]
defaults:
  - env: fetch
  - method: proposed
  - filter: factored
  - learner: tabular
  - _self_

seed: 0
device: cpu
dtype: float32
compile: false          # torch.compile the belief step (filter + revision); equal to eager up to rounding
output_dir: null

bench:
  quick: false
  methods: [normal, proposed]   # the factored filter's rows (make_env, bare) at `sizes`
  projected_methods: [normal, proposed]  # filter=projected rows (model §3b) at `projected_sizes`
  projected_sizes: [64, 1024, 4096]
  quick_projected_sizes: [64]
  sizes: [1, 64, 1024, 4096, 16384]
  cuda_sizes: [65536, 262144, 1048576]
  train_sizes: [64, 1024, 4096]
  quick_sizes: [1, 64]
  quick_train_sizes: [64]
  dqn_sizes: [64, 256]   # DQN training step (env steps/s, gradient updates/s); the size equal to dqn_update_envs is timed interleaved with the plain update
  quick_dqn_sizes: [8]
  dqn_overrides: []      # extra overrides of the DQN learner's config, e.g. [learner.batch_size=64]
  dqn_update_envs: 256   # envs of the dqn_train / dqn_plain / dqn_update rows timed together (train.num_envs)
  compile_sizes: [4096]  # make_env_compiled rows (compile=true beside eager, every method; not in quick mode)
  fast_path_envs: 4096  # fast_path rows: each fast path beside its general path, interleaved (quick: 64)
  generated: [[13, 2], [25, 4], [49, 8], [97, 16]]  # make_env_generated rows: env=generated env.size env.rooms (factored + proposed; not in quick mode)
  generated_envs: 4096
  rocksample: ["7_8", "11_11", "15_15"]  # make_env_rocksample rows: env=rocksample, the factored filter + proposed (not in quick mode)
  rocksample_envs: 4096
  rocksample_exact: [["7_8", 4096], ["11_11", 4096], ["15_15", 256]]  # the exact filter (instance, B): its joint is B x 2^k
  job: true              # train_job row: `python -m dbelief.train` end to end in a subprocess (not in quick mode)
  job_overrides: []      # its overrides, e.g. [learner=dqn,method=normal]
  warmup: 5
  repeats: 5
  min_time_s: 0.3
  num_threads: 1         # as training; the numpy baseline is single-threaded too. null: all cores

hydra:
  run:
    dir: outputs/bench/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
