"""Learners behind one interface (:class:`~dbelief.rl.learners.base.Learner`)."""

from dbelief.rl.learners.base import Learner
from dbelief.rl.learners.dqn import DQNLearner
from dbelief.rl.learners.drqn import DRQNLearner
from dbelief.rl.learners.qmdp import QMDPPlanner
from dbelief.rl.learners.tabular import TabularQLearner

__all__ = ["DQNLearner", "DRQNLearner", "Learner", "QMDPPlanner", "TabularQLearner"]
