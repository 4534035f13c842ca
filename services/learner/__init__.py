"""The learner core as plain library code: normalizers, episode replay, HER and transition augmentation, DDPG,
the `Learner` that ties them together, and the samples-per-insert rate limiter. No transport lives here."""

from .ddpg import DDPG, UpdateMetrics
from .learner import Learner
from .networks import Actor, Critic, actor_weights_to_numpy, load_actor_weights
from .normalizer import RunningNormalizer, normalize_with_stats
from .rate_limiter import SamplesPerInsertLimiter, run_rate_limiter
from .replay import EpisodeReplayBuffer
from .sampling import (
    TransitionBatch,
    concatenate,
    gather_transitions,
    her_future_goals,
    sample_augmented_batch,
    sample_her_batch,
    sample_training_batches,
    sample_transition_indices,
)

__all__ = [
    "DDPG",
    "Actor",
    "Critic",
    "EpisodeReplayBuffer",
    "Learner",
    "RunningNormalizer",
    "SamplesPerInsertLimiter",
    "TransitionBatch",
    "UpdateMetrics",
    "actor_weights_to_numpy",
    "concatenate",
    "gather_transitions",
    "her_future_goals",
    "load_actor_weights",
    "normalize_with_stats",
    "sample_augmented_batch",
    "sample_her_batch",
    "sample_training_batches",
    "sample_transition_indices",
    "run_rate_limiter",
]
