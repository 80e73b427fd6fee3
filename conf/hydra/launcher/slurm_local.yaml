# submitit's local executor: the Slurm code path (job pickling, submitit folders, results),
# run on this machine. `python -m dbelief.train -m hydra/launcher=slurm_local ...`
defaults:
  - submitit_local

timeout_min: 60
cpus_per_task: 1
gpus_per_node: 0
mem_gb: 4
