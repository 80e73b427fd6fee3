# Slurm through submitit: `python -m dbelief.train -m hydra/launcher=slurm hydra.launcher.partition=gpu ...`
# Every field of hydra-submitit-launcher's submitit_slurm is available; these are the usual ones.
defaults:
  - submitit_slurm

partition: null          # your cluster's partition (sinfo lists them)
account: null
timeout_min: 60          # per job; a job past it is killed by Slurm
cpus_per_task: 2
gpus_per_node: 0         # 1 for device=cuda runs
mem_gb: 8
array_parallelism: 64    # jobs of one sweep running at once
max_num_timeout: 0       # re-queue count on timeout
