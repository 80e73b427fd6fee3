# Jeffrey's rule after every filter step, Algorithm 1 (model §6; after Chitnis et al. 2018).
name: jeffrey
init: uniform
params: null           # a params.pt from `python -m dbelief.fit` (fitted values replace the ones below)
revision:
  _target_: dbelief.core.revision.JeffreyRevision
  beta: 0.5
  r: 1.0
  threshold: 0.1
