"""The learner core as plain library code: episode replay, HER and transition augmentation, DDPG, the `Learner`
that ties them together, the samples-per-insert rate limiter, and the training loop (`loop.TrainingLoop`) that the
serial trainer and the learner service both feed. No transport lives here but in `service.py`; the model it trains
(networks, normalizers, the acting policy) is `dcrl.core.agent`, shared with the actors."""

from .ddpg import DDPG, UpdateMetrics
from .learner import Learner
from .rate_limiter import SamplesPerInsertLimiter, run_rate_limiter
from .replay import EpisodeReplayBuffer
from .sampling import (
    TransitionBatch,
    concatenate,
    gather_transitions,
    her_future_goals,
    sample_augmented_batch,
    sample_her_batch,
    sample_training_chunk,
    sample_transition_indices,
)

__all__ = [
    "DDPG",
    "EpisodeReplayBuffer",
    "Learner",
    "SamplesPerInsertLimiter",
    "TransitionBatch",
    "UpdateMetrics",
    "concatenate",
    "gather_transitions",
    "her_future_goals",
    "sample_augmented_batch",
    "sample_her_batch",
    "sample_training_chunk",
    "sample_transition_indices",
    "run_rate_limiter",
]
