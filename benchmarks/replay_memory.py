"""Memory of the replay ring: what its arrays reserve and what a run holds resident as it fills.

The ring's arrays come from np.zeros, whose pages the OS hands out only when they are first written, so a ring sized
for 16 x 10^6 transitions (the paper preset's, docs/strategies.md) costs what it stores. This fills one with
synthetic episodes of the task's shapes and prints the process's resident memory at each step count.

    python benchmarks/replay_memory.py --env dcrl/FetchPnPObstacle-v0 --capacity 16000000 \\
        --fill 500000 1000000 2000000 --out benchmarks/results/replay_memory/paper_capacity.txt
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

import numpy as np
from common import save

from dcrl.core.data import Episode
from dcrl.core.envs import task_spec
from dcrl.services.learner.replay import EpisodeReplayBuffer


def resident_mib() -> float:
    """This process's resident set now, from /proc (the peak from getrusage where /proc is missing)."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="dcrl/FetchPnPObstacle-v0")
    parser.add_argument("--capacity", type=int, default=16_000_000, help="replay.capacity in transitions")
    parser.add_argument("--fill", type=int, nargs="+", default=[500_000, 1_000_000, 2_000_000])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    import dcrl.core.envs.paper  # noqa: F401  (registers the paper's tasks)

    task = task_spec(args.env)
    lines = [f"$ python {' '.join(sys.argv)}"]
    before = resident_mib()
    buffer = EpisodeReplayBuffer(task, args.capacity)
    lines.append(
        f"{task.env_id}: ring of {buffer.capacity_transitions:,} transitions reserves "
        f"{buffer.nbytes / 2**20:,.0f} MiB; "
        f"resident {resident_mib() - before:,.0f} MiB more after allocating it"
    )
    rng = np.random.default_rng(0)
    steps = task.max_episode_steps
    template = Episode(
        observation=rng.normal(size=(steps + 1, task.observation_dim)).astype(np.float32),
        achieved_goal=rng.normal(size=(steps + 1, task.goal_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, task.action_dim)).astype(np.float32),
        goal=rng.normal(size=task.goal_dim).astype(np.float32),
        desired_goal=rng.normal(size=task.goal_dim).astype(np.float32),
        success=False,
        exploration=False,
        policy_version=0,
    )
    for target in sorted(args.fill):
        while buffer.transitions_inserted < min(target, buffer.capacity_transitions):
            buffer.add(template)
        stored_bytes = buffer.nbytes * buffer.episodes_stored / buffer.capacity_episodes
        lines.append(
            f"  {len(buffer):>12,} transitions stored: resident {resident_mib() - before:>8,.0f} MiB "
            f"(their rows: {stored_bytes / 2**20:,.0f} MiB)"
        )
    print("\n".join(lines))
    save(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
