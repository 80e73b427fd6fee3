# Normalization with the bias after every filter step, Eq. 7 (model §6; after Zhang et al. 2012).
name: bias_combine
init: uniform
params: null           # a params.pt from `python -m dbelief.fit` (fitted values replace the ones below)
revision:
  _target_: dbelief.core.revision.Normalization
  beta: 0.5
  r: 1.0
