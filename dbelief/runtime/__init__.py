"""Run-time plumbing for the commands: checkpoints, fitted parameter files."""
