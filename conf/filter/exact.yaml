# The exact joint filter over the model's hidden states (model §3c; fetch: the robot's cell): an
# oracle that shows what the factored filter costs. Only with method=normal (a revision of its
# marginals cannot be put back into the joint); the method's init applies: uniform over the
# hidden states, or `start`.
name: exact
_target_: dbelief.core.exact.ExactFilter
