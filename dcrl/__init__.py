"""dcrl: density-based curriculum for multi-goal reinforcement learning with sparse rewards."""

import os
from typing import TYPE_CHECKING, Any

# OpenMP threads that wait by sleeping, not spinning. Set here, before anything imports torch, because OpenMP reads
# it once, when torch loads it. With the default spin-waiting, a learner on 2 threads ran 4x slower than on 1 (and
# 50x at batch 384) whenever anything else wanted the cores: each of the ~100 parallel regions of an update waits
# for a thread the scheduler has given away (docs/results.md, learner throughput). setdefault: a user's own
# OMP_WAIT_POLICY wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

if TYPE_CHECKING:
    from dcrl.play import load_policy as load_policy


def __getattr__(name: str) -> Any:
    """`dcrl.load_policy` (dcrl/play.py), imported on first use: it needs torch and the simulator, and `import dcrl`
    must stay light (the config and the wire contract load without them)."""
    if name == "load_policy":
        from dcrl.play import load_policy

        return load_policy
    raise AttributeError(f"module 'dcrl' has no attribute {name!r}")
