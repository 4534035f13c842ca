"""What a learner's resume checkpoint costs with a full replay, under the paper preset's shapes (FetchPush-v4).

The resume checkpoint (`TrainingLoop.state_dict`, written by `save_atomically`: torch.save, fsync, rename) holds the
learner (networks, Adam, normalizers), the limiter, the counters and the whole replay. This builds the paper
preset's learner, fills its replay to capacity (`replay.capacity` transitions, 1,000,000 by default: 20,000
FetchPush episodes of random values; the bytes do not depend on them), and times `--repeats` writes of the whole
checkpoint and one load; beside them, what the same write costs for the episodes of `--recent-env-steps` only (the
share of the replay added since a checkpoint that many env steps earlier), which is what an incremental writer
would add per checkpoint.

    python benchmarks/checkpoint_cost.py --out benchmarks/results/checkpoint_cost/fetchpush.json
"""

from __future__ import annotations

import dcrl  # noqa: F401  (first: it chooses the OpenMP wait policy, which torch reads once, when it loads)

# isort: split
import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dcrl.checkpoint import load_checkpoint, save_atomically
from dcrl.config import RunConfig
from dcrl.services.learner.loop import TrainingLoop


def fill_replay(loop: TrainingLoop, rng: np.random.Generator) -> int:
    """Fill the replay ring to capacity with random whole episodes, straight into its arrays; episodes stored."""
    buffer = loop.learner.buffer
    for name in ("observation", "achieved_goal", "action", "goal"):
        array = getattr(buffer, name)
        array[...] = rng.standard_normal(array.shape, dtype=np.float32)
    buffer._episodes_inserted = buffer.capacity_episodes
    return buffer.episodes_stored


def timed_write(state: dict, path: Path) -> tuple[float, int]:
    started = time.perf_counter()
    save_atomically(state, path)
    return time.perf_counter() - started, path.stat().st_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="FetchPush-v4")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--recent-env-steps", type=int, default=15_000)
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temporary folder)")
    parser.add_argument("--out", type=Path, default=None, help="JSON file of the results")
    args = parser.parse_args()

    config = RunConfig.from_preset("paper", {"env_id": args.env, "device": "cpu"})
    loop = TrainingLoop(config, None)
    episodes = fill_replay(loop, np.random.default_rng(0))
    buffer = loop.learner.buffer
    recent = min(episodes, args.recent_env_steps // buffer.steps_per_episode)
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        path = Path(folder) / "learner-resume.pt"
        writes = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            state = loop.state_dict()
            gather = time.perf_counter() - started
            seconds, size = timed_write(state, path)
            writes.append({"state_dict_seconds": gather, "write_seconds": seconds, "bytes": size})
        started = time.perf_counter()
        load_checkpoint(path)
        load_seconds = time.perf_counter() - started
        segment = {
            name: torch.from_numpy(getattr(buffer, name)[:recent].copy())
            for name in ("observation", "achieved_goal", "action", "goal")
        }
        segment_seconds, segment_bytes = timed_write(segment, Path(folder) / "segment.pt")
        without_replay = loop.learner.state_dict(include_replay=False)
        rest_seconds, rest_bytes = timed_write(without_replay, Path(folder) / "learner.pt")
    result = {
        "env_id": args.env,
        "preset": "paper",
        "replay_capacity_transitions": config.replay.capacity,
        "replay_episodes": episodes,
        "replay_array_bytes": buffer.nbytes,
        "full_checkpoint": writes,
        "full_checkpoint_load_seconds": load_seconds,
        "recent_env_steps": args.recent_env_steps,
        "recent_episodes": recent,
        "recent_segment_write_seconds": segment_seconds,
        "recent_segment_bytes": segment_bytes,
        "learner_without_replay_write_seconds": rest_seconds,
        "learner_without_replay_bytes": rest_bytes,
        "torch_threads": torch.get_num_threads(),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
