"""Checkpoint files: written atomically, read without unpickling arbitrary objects.

A checkpoint is a nested dict of tensors, numbers, strings, lists and dicts (numpy generator states are dicts of
ints), saved with torch.save and read with `torch.load(weights_only=True)`, which refuses anything else: a
checkpoint from a stranger cannot run code. Writes are atomic and durable (`dcrl.core.files.atomic_write`): a crash
mid-write leaves the previous checkpoint whole, and a file that `save_atomically` returned from is on disk under its
name (what the replay segments of a resume checkpoint rely on before deleting the files it no longer lists).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcrl.core.data import NormalizerStats, PolicySnapshot
from dcrl.core.files import atomic_write


def save_atomically(state: dict[str, Any], path: Path) -> None:
    """torch.save to `path`, whole or not at all (`dcrl.core.files.atomic_write`)."""
    with atomic_write(path) as handle:
        torch.save(state, handle)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint written by `save_atomically`, loaded onto the CPU with weights-only unpickling."""
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    state = torch.load(path, weights_only=True, map_location="cpu")
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a dcrl checkpoint (it holds a {type(state).__name__}, not a dict)")
    return state


def array_to_tensor(array: np.ndarray) -> torch.Tensor:
    """A copy of a numpy array as a tensor, for a checkpoint."""
    return torch.from_numpy(np.array(array, copy=True))


def tensor_to_array(tensor: torch.Tensor, dtype: type[np.generic] = np.float32) -> np.ndarray:
    return tensor.numpy().astype(dtype, copy=True)


def snapshot_state(snapshot: PolicySnapshot) -> dict[str, Any]:
    return {
        "version": snapshot.version,
        "actor_weights": {name: array_to_tensor(value) for name, value in snapshot.actor_weights.items()},
        "critic_weights": {name: array_to_tensor(value) for name, value in snapshot.critic_weights.items()},
        "observation_stats": [
            array_to_tensor(snapshot.observation_stats.mean),
            array_to_tensor(snapshot.observation_stats.std),
        ],
        "goal_stats": [array_to_tensor(snapshot.goal_stats.mean), array_to_tensor(snapshot.goal_stats.std)],
    }


def snapshot_from_state(state: dict[str, Any]) -> PolicySnapshot:
    return PolicySnapshot(
        version=int(state["version"]),
        actor_weights={name: tensor_to_array(value) for name, value in state["actor_weights"].items()},
        critic_weights={name: tensor_to_array(value) for name, value in state["critic_weights"].items()},
        observation_stats=NormalizerStats(*(tensor_to_array(t) for t in state["observation_stats"])),
        goal_stats=NormalizerStats(*(tensor_to_array(t) for t in state["goal_stats"])),
    )


def arrays_to_tensors(state: Any) -> Any:
    """A state of nested dicts and lists with every numpy array turned into a tensor: weights-only loadable."""
    return _convert_leaves(state, np.ndarray, array_to_tensor)


def tensors_to_arrays(state: Any) -> Any:
    """The inverse of `arrays_to_tensors`: every tensor of a loaded state back into a numpy array."""
    return _convert_leaves(state, torch.Tensor, tensor_to_array)


def _convert_leaves(state: Any, leaf_type: type, convert: Callable[[Any], Any]) -> Any:
    """`state` with its nested dicts and lists rebuilt and `convert` applied to every value of `leaf_type` in them;
    any other value stays as it is."""
    if isinstance(state, leaf_type):
        return convert(state)
    if isinstance(state, dict):
        return {key: _convert_leaves(value, leaf_type, convert) for key, value in state.items()}
    if isinstance(state, list):
        return [_convert_leaves(value, leaf_type, convert) for value in state]
    return state
