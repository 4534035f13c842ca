"""torch.compile of the networks against eager, for one DDPG update at the paper batch, side by side in one process.

The four networks' forward passes are compiled (inductor, static shapes) and both learners take the same batch in
alternating rounds; the ratio is the median of the per-round ratios. The compile time is paid again by every
process that starts a learner (every resume and every restarted service).

    python benchmarks/compiled_update.py --precision bf16 --threads 1 --out benchmarks/results/compiled_update/bf16.txt
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import save

from dcrl.core.config import DDPGConfig
from dcrl.core.device import Precision
from dcrl.core.envs import task_spec
from dcrl.services.learner import DDPG
from dcrl.services.learner.ddpg import TensorBatch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--precision", default="bf16", choices=[p.value for p in Precision])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rows", type=int, default=6144, help="transitions per update (4,096 HER + 2,048 augmented)")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--updates", type=int, default=3, help="updates per contender and round")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    task = task_spec("FetchPush-v4")
    rng = np.random.default_rng(0)
    shapes = [(args.rows, task.observation_dim), (args.rows, task.action_dim), (args.rows,)]
    shapes += [(args.rows, task.observation_dim), (args.rows, task.goal_dim)]
    batch = TensorBatch(*(torch.from_numpy(rng.normal(size=s).astype(np.float32)) for s in shapes))
    config = DDPGConfig(batch_size=4096, precision=Precision(args.precision))
    eager, compiled = DDPG(task, config, seed=0), DDPG(task, config, seed=0)
    for name in ("actor", "critic", "target_actor", "target_critic"):
        network = getattr(compiled, name)
        network.forward = torch.compile(network.forward, dynamic=False)
    lines = [f"$ python {' '.join(sys.argv)}", f"torch {torch.__version__}, {args.threads} thread(s), {args.precision}"]
    started = time.perf_counter()
    for _ in range(2):
        compiled.train_step(batch)
    lines.append(f"compile and first 2 updates: {time.perf_counter() - started:.1f} s")
    for _ in range(2):
        eager.train_step(batch)
    seconds: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(args.rounds):
        for name, ddpg in (("eager", eager), ("compiled", compiled)):
            start = time.perf_counter()
            for _ in range(args.updates):
                ddpg.train_step(batch)
            seconds[name].append((time.perf_counter() - start) / args.updates)
    for name, values in seconds.items():
        lines.append(f"{name:<9} {1e3 * statistics.median(values):7.1f} ms/update")
    ratio = statistics.median(e / c for e, c in zip(seconds["eager"], seconds["compiled"], strict=True))
    lines.append(f"compiled / eager update rate: {ratio:.2f}")
    print("\n".join(lines))
    save(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
