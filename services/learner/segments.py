"""The replay of a resume checkpoint, written incrementally as segment files beside it.

A resume checkpoint holding the whole replay costs seconds per GB to write (docs/results.md, "What a resume
checkpoint costs"); the episodes inserted since the previous one cost milliseconds. So each resume checkpoint writes
only those into a new segment file, `<checkpoint stem>-replay/<first>-<end>.pt` (episodes numbered in insertion
order, `end` excluded), and lists every segment that still holds an episode of the ring, with the ring's position.

Crash safety follows from the order of the writes. A segment is written atomically and fsynced before the checkpoint
that lists it, and the checkpoint replaces the previous one atomically. Files the checkpoint on disk does not list
are deleted only after it is on disk: segments whose episodes the ring has all overwritten, and whatever a crash left
(a segment written for a checkpoint that never was, a cut `.tmp`). A crash at any point therefore leaves the previous
checkpoint and every segment it lists. A new segment never takes the name of a listed one: it starts where the last
listed one ends.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcrl.core.checkpoint import load_checkpoint, save_atomically

from .replay import EpisodeReplayBuffer

SEGMENTS_FORMAT = 1
ARRAYS = ("observation", "achieved_goal", "action", "goal")


def segment_folder(checkpoint: Path) -> Path:
    """Where the segments of the resume checkpoint `checkpoint` lie: one folder per checkpoint file."""
    return checkpoint.with_name(f"{checkpoint.stem}-replay")


@dataclass(frozen=True)
class Segment:
    """Episodes [first, end) in insertion order."""

    first: int
    end: int

    @property
    def file_name(self) -> str:
        return f"{self.first:012d}-{self.end:012d}.pt"


def episode_slots(buffer: EpisodeReplayBuffer, first: int, end: int) -> np.ndarray:
    return np.arange(first, end) % buffer.capacity_episodes


def episode_rows(buffer: EpisodeReplayBuffer, name: str, first: int, end: int) -> np.ndarray:
    """The rows of array `name` that hold episodes [first, end): a view where they do not wrap around the ring
    (a whole ring written at once is then not copied), else a copy."""
    array = getattr(buffer, name)
    start = first % buffer.capacity_episodes
    if start + end - first <= buffer.capacity_episodes:
        return array[start : start + end - first]
    return array[episode_slots(buffer, first, end)]


def oldest_stored(buffer: EpisodeReplayBuffer) -> int:
    """The insertion number of the oldest episode the ring still holds."""
    return buffer.episodes_inserted - buffer.episodes_stored


class ReplaySegments:
    """The segments that the resume checkpoint on disk lists, and how to write, commit and load the next ones."""

    def __init__(self) -> None:
        self.listed: list[Segment] = []
        self.end = 0  # episodes before this one are in listed segments, or overwritten by the ring

    def write(self, buffer: EpisodeReplayBuffer, folder: Path) -> dict[str, Any]:
        """Write the episodes inserted since the last commit as a segment; the manifest for the next checkpoint."""
        inserted = buffer.episodes_inserted
        oldest = oldest_stored(buffer)
        segments = [segment for segment in self.listed if segment.end > oldest]
        first = max(self.end, oldest)
        if first < inserted:
            segment = Segment(first, inserted)
            arrays = {name: torch.from_numpy(episode_rows(buffer, name, first, inserted)) for name in ARRAYS}
            folder.mkdir(parents=True, exist_ok=True)
            save_atomically({"format": SEGMENTS_FORMAT, "first": first, "end": inserted, **arrays},
                            folder / segment.file_name)  # fmt: skip
            segments.append(segment)
        return {
            "format": SEGMENTS_FORMAT,
            "folder": folder.name,
            "capacity_episodes": buffer.capacity_episodes,
            "episodes_inserted": inserted,
            "segments": [[segment.first, segment.end] for segment in segments],
        }

    def commit(self, manifest: dict[str, Any], folder: Path) -> None:
        """The checkpoint listing `manifest` is on disk: it is the one to follow, and nothing else in `folder` is
        needed any more (overwritten segments, and what a crash left)."""
        self.listed = listed_segments(manifest)
        self.end = int(manifest["episodes_inserted"])
        keep = {segment.file_name for segment in self.listed}
        if folder.is_dir():
            for path in folder.iterdir():
                if path.name not in keep:
                    path.unlink()

    def load(self, buffer: EpisodeReplayBuffer, manifest: dict[str, Any], checkpoints: Path) -> None:
        """Fill the ring from the segments `manifest` lists (in its folder under `checkpoints`, the folder of the
        checkpoint), at the position it records."""
        if manifest.get("format") != SEGMENTS_FORMAT:
            raise ValueError(f"the checkpoint's replay is not in segments of format {SEGMENTS_FORMAT}")
        name = str(manifest["folder"])
        if Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"the checkpoint names its replay folder {name!r}: a checkpoint's is a folder beside it")
        folder = checkpoints / name
        if int(manifest["capacity_episodes"]) != buffer.capacity_episodes:
            raise ValueError(
                f"the checkpoint's replay is a ring of {manifest['capacity_episodes']} episodes, this buffer has "
                f"{buffer.capacity_episodes}: build the learner with the checkpoint's replay.capacity"
            )
        inserted = int(manifest["episodes_inserted"])
        segments = listed_segments(manifest)
        oldest = max(inserted - buffer.capacity_episodes, 0)
        check_coverage(segments, oldest, inserted, folder)
        for segment in segments:
            read_segment(buffer, segment, oldest, folder)
        buffer.set_position(inserted)
        self.listed = segments
        self.end = inserted


def listed_segments(manifest: dict[str, Any]) -> list[Segment]:
    return [Segment(int(first), int(end)) for first, end in manifest["segments"]]


def check_coverage(segments: list[Segment], oldest: int, inserted: int, folder: Path) -> None:
    """The segments hold every episode of the ring, [oldest, inserted), in order and without a gap."""
    covered = segments[0].first if segments else inserted
    if covered > oldest:
        raise ValueError(f"the checkpoint's segments in {folder} start at episode {covered}, the ring at {oldest}")
    for segment in segments:
        if segment.first > covered or segment.end <= segment.first:
            raise ValueError(f"the checkpoint's segments in {folder} leave a gap at episode {covered}")
        covered = segment.end
    if covered != inserted:
        raise ValueError(f"the checkpoint's segments in {folder} end at episode {covered}, the ring at {inserted}")


def read_segment(buffer: EpisodeReplayBuffer, segment: Segment, oldest: int, folder: Path) -> None:
    """Copy the episodes of `segment` that the ring still holds (from `oldest` on) into their slots."""
    path = folder / segment.file_name
    if not path.is_file():
        raise FileNotFoundError(
            f"the resume checkpoint lists the replay segment {path}, which is gone: the run cannot resume with its "
            "replay (start it again, or restore the segment)"
        )
    state = load_checkpoint(path)
    if (int(state["first"]), int(state["end"])) != (segment.first, segment.end):
        raise ValueError(f"{path} holds episodes {state['first']}-{state['end']}, not those its name says")
    skip = max(oldest - segment.first, 0)
    first = segment.first + skip
    for name in ARRAYS:
        rows = state[name][skip:].numpy()
        target = getattr(buffer, name)
        if rows.shape != (segment.end - first, *target.shape[1:]):
            raise ValueError(
                f"{path} stores {name} of shape {tuple(rows.shape[1:])}, {buffer.task.env_id} needs "
                f"{target.shape[1:]}: it comes from another task"
            )
        start = first % buffer.capacity_episodes
        if start + len(rows) <= buffer.capacity_episodes:  # a slice where the episodes do not wrap: no index array
            target[start : start + len(rows)] = rows
        else:
            target[episode_slots(buffer, first, segment.end)] = rows
