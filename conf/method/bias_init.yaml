# The bias belief (Eq. 6) as the initial belief, no revision (model §6; after Amiri et al. 2020).
name: bias_init
init: bias
params: null           # a params.pt from `python -m dbelief.fit` (fitted values replace the ones below)
revision:
  _target_: dbelief.core.revision.NoRevision
