# The exact joint filter over the robot's cell (model §3c): an oracle that shows what the
# factored filter costs. Only with method=normal (a revision of its marginals cannot be put
# back into the joint); the method's init applies: uniform over free cells, or `start`.
name: exact
