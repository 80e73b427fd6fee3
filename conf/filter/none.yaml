# No filter (model §7c): no belief at all; the learner reads the raw observations (one-hot
# o_x, o_y, o_l and the previous action, with the context: heading, holding). Only a learner
# with memory of its own can use it (learner=drqn); tabular, qmdp and dqn refuse it.
name: none
