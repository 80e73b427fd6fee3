# Plain factored filter, no domain knowledge (model §6).
name: normal
init: uniform
params: null           # a params.pt from `python -m dbelief.fit` (fitted values replace the ones below)
revision:
  _target_: dbelief.core.revision.NoRevision
