"""Run-time plumbing for the commands: the training loop, checkpoints and run dirs, fitted
parameter files, loggers, the gymnasium wrapper."""
