"""Learners behind one interface (:class:`~dbelief.learners.base.Learner`)."""

from dbelief.learners.base import Learner
from dbelief.learners.tabular import TabularQLearner

__all__ = ["Learner", "TabularQLearner"]
