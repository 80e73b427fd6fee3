"""The TorchRL side: belief transforms over any domain's batched env, learners as policies,
rollouts and evaluation, and the builders that assemble them from config."""
