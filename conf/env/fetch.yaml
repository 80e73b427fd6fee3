# The fetch domain (model §1-2). Every key is a keyword argument of dbelief.domains.fetch.FetchEnv
# (an env config without `_target_` is the fetch task; conf/env/model.yaml runs any other model).
# '#' is a wall; every other character is the cell's area, in the order of `areas`.
map:
  - "11111#c#22222"
  - "11111#c#22222"
  - "11111ccc22222"
  - "11111#c#22222"
  - "11111#c#22222"
  - "######c######"
  - "hhhhhhhhhhhhh"
  - "hhhhhhhhhhhhh"
  - "hhhhhhhhhhhhh"
  - "hhhhhhhhhhhhh"
  - "hhhhhhhhhhhhh"
  - "hhhhhhhhhhhhh"
  - "hhhhhhhhhhhhh"
map_file: null         # a text file of map rows (lines "# ..." are comments); set, it replaces map
areas: "1c2h"          # l = 0 room1, 1 corridor, 2 room2, 3 hall
hall: h                # the area that start=hall draws from
target: [0, 0]         # red
object: [0, 12]        # blue
p: 0.3                 # P(o = true value), Eq. 8
obs_radius: 2          # observation window [v - 2, v + 2]
max_steps: 200         # truncation
move_success: 1.0      # P(a Move that would succeed moves)
collision_ends_episode: true
start: hall            # hall | any | [x, y, d]
