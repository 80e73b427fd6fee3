# The proposed pipeline, Normalization(JeffreyRevision(b, b*), b*), with beta, r, the
# threshold, the temperature, the knowledge (and optionally the transitions) fitted by
# `python -m dbelief.fit` (which writes params.pt in its run dir). Use it with
# `method=learned method.params=PATH`; any other method takes `method.params=PATH` too.
name: learned
init: uniform
params: null             # path to a params.pt written by dbelief.cli.fit (required outside fit)
revision:
  _target_: dbelief.core.revision.JeffreyNormalization
  beta: 0.5
  r: 1.0
  threshold: 0.1
  temperature: 0.05      # > 0: the relaxed Jeffrey step, so threshold and temperature get gradients
