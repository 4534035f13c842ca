"""The curriculum core: goal buffers, KDE density models, Eq. 2-6, goal augmentation, epsilon and GoalStrategy."""

from .buffers import GoalBuffer
from .density import GoalDensityModel
from .selection import (
    achieved_goal_sample_probability,
    augment_goals,
    desired_goal_probability,
    element_wise_entropy,
    explore_ratio,
    normalized_entropy,
    rank_by_density,
    rank_by_entropy,
    sample_achieved_goals,
    top_exploration_goals,
)
from .strategy import DensityCurriculum, GoalStrategy, NoCurriculum, make_goal_strategy
from .success import TestSuccessWindow

__all__ = [
    "DensityCurriculum",
    "GoalBuffer",
    "GoalDensityModel",
    "GoalStrategy",
    "NoCurriculum",
    "TestSuccessWindow",
    "achieved_goal_sample_probability",
    "augment_goals",
    "desired_goal_probability",
    "element_wise_entropy",
    "explore_ratio",
    "make_goal_strategy",
    "normalized_entropy",
    "rank_by_density",
    "rank_by_entropy",
    "sample_achieved_goals",
    "top_exploration_goals",
]
