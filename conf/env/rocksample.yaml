# RockSample(n, k) (docs/model.md, "RockSample"): the published layouts 7_8 and 11_11, or
# <n>_<k> with rocks drawn from map_seed (e.g. 15_15). Every key is a keyword argument of
# dbelief.domains.rocksample.RockSampleEnv. Report the discounted return (eval.json's
# mean_discounted_return); learners that discount should use learner.gamma=0.95.
_target_: dbelief.domains.rocksample.env.RockSampleEnv
instance: "7_8"        # 7_8 | 11_11 | <n>_<k>; null: give n and k (and optionally rocks, start_cell)
n: null
k: null
rocks: null            # [[x, y], ...] with n: a layout of your own
start_cell: null       # [x, y] with rocks (default (0, n // 2))
map_seed: 0            # the rocks of a drawn instance
correlation: 0.5       # c in [0.5, 1]: rocks of one group agree with probability c^2 + (1 - c)^2
groups: null           # [[0, 2], [1, 4], ...]; null: nearest-neighbour pairs (docs/model.md)
d0: 20.0               # the sensor's half-efficiency distance
discount: 0.95         # gamma of the reported discounted return (and of QMDP's values)
max_steps: 200
