# Plain factored filter, no domain knowledge (SPEC §6).
name: normal
init: uniform
revision:
  _target_: dbelief.revision.NoRevision
