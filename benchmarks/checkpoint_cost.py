"""What a learner's resume checkpoint costs with a full replay, under the paper preset's shapes (FetchPush-v4).

A resume checkpoint holds the learner (networks, Adam, normalizers), the limiter, the counters and the replay. This
builds the paper preset's learner, fills its replay to capacity (`replay.capacity` transitions: FetchPush episodes
of random values; the bytes do not depend on them) and times, each written by `save_atomically` (torch.save, fsync,
rename, fsync of the folder):

- the whole checkpoint, replay included in it, `--repeats` times, and one load: a checkpoint that rewrites its
  replay every time;
- the incremental path the learner takes (`TrainingLoop.save_resume_checkpoint`, `services/learner/segments.py`):
  a first checkpoint that writes the whole ring as one segment (only a ring filled before any checkpoint, as here,
  has that much to write at once), then `--repeats` checkpoints each after `--recent-env-steps` more env steps
  (episodes written into the ring, overwriting the oldest), which write only those episodes as a new segment
  beside the checkpoint, and a resume from the last one (`TrainingLoop.load_state_dict`, every segment read).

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
from common import save

from dcrl.core.checkpoint import load_checkpoint, save_atomically
from dcrl.core.config import RunConfig
from dcrl.core.runs import LEARNER_CHECKPOINT, RunFolder
from dcrl.services.learner.loop import TrainingLoop
from dcrl.services.learner.segments import segment_folder


def fill_replay(loop: TrainingLoop, rng: np.random.Generator) -> int:
    """Fill the replay ring to capacity with random whole episodes, straight into its arrays; episodes stored."""
    buffer = loop.learner.buffer
    for name in ("observation", "achieved_goal", "action", "goal"):
        array = getattr(buffer, name)
        array[...] = rng.standard_normal(array.shape, dtype=np.float32)
    buffer._episodes_inserted = buffer.capacity_episodes
    return buffer.episodes_stored


def insert_random_episodes(loop: TrainingLoop, episodes: int, rng: np.random.Generator) -> None:
    """`episodes` more random episodes into the ring (overwriting its oldest), counted as the loop counts them."""
    buffer = loop.learner.buffer
    slots = np.arange(buffer.episodes_inserted, buffer.episodes_inserted + episodes) % buffer.capacity_episodes
    for name in ("observation", "achieved_goal", "action", "goal"):
        array = getattr(buffer, name)
        array[slots] = rng.standard_normal((episodes, *array.shape[1:]), dtype=np.float32)
    buffer.set_position(buffer.episodes_inserted + episodes)
    loop.env_steps += episodes * buffer.steps_per_episode
    loop.episodes += episodes


def timed_write(state: dict, path: Path) -> tuple[float, int]:
    started = time.perf_counter()
    save_atomically(state, path)
    return time.perf_counter() - started, path.stat().st_size


def folder_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.iterdir())


def timed_incremental(loop: TrainingLoop, folder: Path, recent: int, repeats: int) -> dict:
    """The learner's own resume checkpoints into the run folder `folder`: the first, then `repeats` incremental
    ones `recent` episodes apart, and a resume from the last."""
    checkpoint = folder / "checkpoints" / LEARNER_CHECKPOINT
    segments = segment_folder(checkpoint)

    def save() -> dict:
        before = folder_bytes(segments) if segments.is_dir() else 0
        started = time.perf_counter()
        loop.save_resume_checkpoint(LEARNER_CHECKPOINT, loop.state_dict)
        seconds = time.perf_counter() - started
        return {
            "write_seconds": seconds,
            "checkpoint_bytes": checkpoint.stat().st_size,
            "segment_files": len(list(segments.iterdir())),
            "segment_bytes_added": folder_bytes(segments) - before,
        }

    first = save()
    rng = np.random.default_rng(1)
    writes = []
    for _ in range(repeats):
        insert_random_episodes(loop, recent, rng)
        writes.append(save())
    started = time.perf_counter()
    resumed = TrainingLoop(loop.config, None)
    resumed.load_state_dict(load_checkpoint(checkpoint), checkpoint.parent)
    load_seconds = time.perf_counter() - started
    buffer, again = loop.learner.buffer, resumed.learner.buffer
    assert again.episodes_inserted == buffer.episodes_inserted
    assert np.array_equal(again.observation, buffer.observation), "the resumed ring differs from the saved one"
    return {"first_write": first, "incremental_writes": writes, "resume_seconds": load_seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="FetchPush-v4")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--recent-env-steps", type=int, default=15_000)
    parser.add_argument("--capacity", type=int, default=None, help="replay transitions (default: the preset's)")
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temporary folder)")
    parser.add_argument("--out", type=Path, default=None, help="JSON file of the results")
    args = parser.parse_args()

    replay = {"replay": {"capacity": args.capacity}} if args.capacity is not None else {}
    config = RunConfig.from_preset("paper", {"env_id": args.env, "device": "cpu", **replay})
    loop = TrainingLoop(config, None)
    episodes = fill_replay(loop, np.random.default_rng(0))
    buffer = loop.learner.buffer
    recent = min(episodes, args.recent_env_steps // buffer.steps_per_episode)
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        path = Path(folder) / "learner-resume.pt"
        writes = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            state = {**loop.state_dict(), "learner": loop.learner.state_dict(include_replay=True)}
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
        path.unlink()
        loop.run_folder = RunFolder(Path(folder) / "run", config, tensorboard=False)
        incremental = timed_incremental(loop, Path(folder) / "run", recent, args.repeats)
        loop.run_folder.close()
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
        "incremental": incremental,
        "torch_threads": torch.get_num_threads(),
    }
    text = json.dumps(result, indent=2)
    print(text)
    save(args.out, text)


if __name__ == "__main__":
    main()
