"""The agent model that the learner trains and the actors run: one place both sides import, importing neither.

- `networks`: the goal-conditioned actor and critic (UVFA MLPs), their weight init and their wire form.
- `normalizer`: the running observation and goal normalizers, and normalization with fixed statistics.
- `policy`: the deterministic `Policy` an actor rebuilds from a learner's `PolicySnapshot`.
- `goals`: which goal an episode pursues, one `GoalSelector` per strategy (the rollout's extension point).
- `mega`: MEGA's and OMEGA's choice among valued candidate goals.
- `rollout`: one episode with exploration noise and the selector's goal, and test-success evaluation.
"""

from .goals import EpisodeStart, GoalChoice, GoalSelector, make_goal_selector
from .networks import MAX_ACTION, Actor, Critic, init_weights, load_weights, weights_to_numpy
from .normalizer import RunningNormalizer, normalize_with_stats
from .policy import Policy
from .rollout import ExplorationNoise, evaluate, run_episode

__all__ = [
    "MAX_ACTION",
    "Actor",
    "Critic",
    "ExplorationNoise",
    "Policy",
    "RunningNormalizer",
    "weights_to_numpy",
    "EpisodeStart",
    "GoalChoice",
    "GoalSelector",
    "make_goal_selector",
    "evaluate",
    "init_weights",
    "load_weights",
    "normalize_with_stats",
    "run_episode",
]
