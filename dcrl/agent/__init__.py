"""The agent model that the learner trains and the actors run: one place both sides import, importing neither.

- `networks`: the goal-conditioned actor and critic (UVFA MLPs), their weight init and their wire form.
- `normalizer`: the running observation and goal normalizers, and normalization with fixed statistics.
- `policy`: the deterministic `Policy` an actor rebuilds from a learner's `PolicySnapshot`.
- `rollout`: one episode with exploration noise and the curriculum's goals, and test-success evaluation.
"""

from .networks import MAX_ACTION, Actor, Critic, actor_weights_to_numpy, init_weights, load_actor_weights
from .normalizer import RunningNormalizer, normalize_with_stats
from .policy import Policy
from .rollout import ExplorationNoise, choose_goal, evaluate, run_episode

__all__ = [
    "MAX_ACTION",
    "Actor",
    "Critic",
    "ExplorationNoise",
    "Policy",
    "RunningNormalizer",
    "actor_weights_to_numpy",
    "choose_goal",
    "evaluate",
    "init_weights",
    "load_actor_weights",
    "normalize_with_stats",
    "run_episode",
]
