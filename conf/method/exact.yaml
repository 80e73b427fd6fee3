# The exact joint filter over the robot's cell (x, y; l is the cell's area): an oracle that
# shows what the factored filter of Eq. 1 costs. Same keys as every method (belief_x/_y/_l).
name: exact
init: uniform            # uniform over free cells (the knowledge the other methods get) | start
transform:
  _target_: dbelief.rl.exact_transform.ExactBeliefTransform.from_map
