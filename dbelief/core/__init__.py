"""The torch-only core: the discrete factored POMDP (``model.py``, docs/model.md "The model"),
revision operators (paper Eq. 7, Algorithm 1), the bias belief and knowledge (Eqs. 5-6), the
belief filters behind one interface (``filter.py``: factored, projected, exact) and
:class:`~dbelief.core.update.BeliefUpdate`, the whole belief recursion of Algorithm 2.
Nothing here imports TorchRL, tensordict, Hydra, gymnasium or a domain, so the operators can be
dropped into any torch model."""
