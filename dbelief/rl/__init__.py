"""The TorchRL side: belief transforms over the batched fetch env, learners as policies,
rollouts and evaluation, and the builders that assemble them from config."""
