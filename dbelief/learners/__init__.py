"""Learners behind one interface (:class:`~dbelief.learners.base.Learner`)."""

from dbelief.learners.base import Learner
from dbelief.learners.dqn import DQNLearner
from dbelief.learners.qmdp import QMDPPlanner
from dbelief.learners.tabular import TabularQLearner

__all__ = ["DQNLearner", "Learner", "QMDPPlanner", "TabularQLearner"]
