# The exact joint filter is a filter now, not a method: `filter=exact method=normal` (model §3c).
# Kept so that `method=exact` fails with that message instead of "config not found".
name: exact
init: uniform
removed: "the exact joint filter is the filter group's now: use filter=exact method=normal"
