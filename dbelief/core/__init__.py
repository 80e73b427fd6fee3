"""The torch-only core: revision operators (paper Eq. 7, Algorithm 1), the bias belief and
knowledge (Eqs. 5-6) and the belief filters. Nothing here imports TorchRL, tensordict, Hydra or
gymnasium, so the operators can be dropped into any torch model."""
