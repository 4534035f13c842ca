"""Every random stream of a run derives from its one seed here, so serial and distributed runs share seeds."""

from __future__ import annotations

import numpy as np

# Stream ids: each component draws from its own child of SeedSequence(seed), so adding an actor or an
# evaluation never shifts another component's random numbers.
_LEARNER, _CURRICULUM, _EVALUATION, _ACTOR = 0, 1, 2, 3


def _child(seed: int, *stream: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(entropy=seed, spawn_key=stream)


def learner_rng(seed: int) -> np.random.Generator:
    """Replay sampling and relabeling of the learner."""
    return np.random.default_rng(_child(seed, _LEARNER))


def curriculum_rng(seed: int) -> np.random.Generator:
    """Goal sampling and augmentation of the curriculum."""
    return np.random.default_rng(_child(seed, _CURRICULUM))


def actor_rng(seed: int, actor_id: int) -> np.random.Generator:
    """Action noise and goal choice of one actor."""
    return np.random.default_rng(_child(seed, _ACTOR, actor_id))


def actor_env_seed(seed: int, actor_id: int) -> int:
    """The seed of an actor's first env.reset: later resets continue the env's own stream."""
    return int(_child(seed, _ACTOR, actor_id, 1).generate_state(1)[0])


def evaluation_rng(seed: int, evaluator_id: int = 0) -> np.random.Generator:
    return np.random.default_rng(_child(seed, _EVALUATION, evaluator_id))


def evaluation_env_seed(seed: int, evaluator_id: int = 0) -> int:
    return int(_child(seed, _EVALUATION, evaluator_id, 1).generate_state(1)[0])


def curriculum_env_seed(seed: int) -> int:
    """The seed of the curriculum's own env (HGG draws the tasks it matches from it)."""
    return int(_child(seed, _CURRICULUM, 1).generate_state(1)[0])
