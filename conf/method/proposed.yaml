# The paper's method: Normalization(JeffreyRevision(b, b*), b*), one beta and r (model §6).
name: proposed
init: uniform
params: null           # a params.pt from `python -m dbelief.fit` (fitted values replace the ones below)
revision:
  _target_: dbelief.core.revision.JeffreyNormalization
  beta: 0.5
  r: 1.0
  threshold: 0.1
