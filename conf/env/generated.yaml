# A generated fetch map (docs/model.md, "Generated maps"): an N x N grid with R rooms in a row
# above the hall, made from `size`, `rooms` and `map_seed` (the same three give the same map on
# any machine). The rules, observations and knowledge are the fetch task's (model §1-4). Every
# other key is a keyword argument of dbelief.domains.fetch.FetchEnv, as in conf/env/fetch.yaml.
_target_: dbelief.domains.fetch.env.GeneratedFetchEnv
size: 25               # N >= 9; N >= 3 R - 1 so that R rooms of width >= 2 fit
rooms: 4               # R in [2, 16]
map_seed: 0            # the map's own seed, separate from the run's `seed`
p: 0.3                 # P(o = true value), Eq. 8
obs_radius: 2          # observation window [v - 2, v + 2], the area window [l - 2, l + 2]
max_steps: null        # null: max(200, 8 N)
move_success: 1.0      # P(a Move that would succeed moves)
collision_ends_episode: true
start: hall            # hall | any | [x, y, d]
