# Any discrete factored POMDP (docs/model.md, "The model"), sampled by the generic batched env.
# `env.model` is the dotted path of a function that returns a dbelief.core.model.FactoredPOMDP,
# importable from where you run (e.g. examples.corridor_model.corridor from the repository root);
# `env.model_args` are its keyword arguments.
_target_: dbelief.domains.model_env.ModelEnv
model: examples.corridor_model.corridor
model_args: {}
max_steps: 50
