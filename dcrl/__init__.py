"""dcrl: density-based curriculum for multi-goal reinforcement learning with sparse rewards."""

import os

# OpenMP threads that wait by sleeping, not spinning. Set here, before anything imports torch, because OpenMP reads
# it once, when torch loads it. With the default spin-waiting, a learner on 2 threads ran 4x slower than on 1 (and
# 50x at batch 384) whenever anything else wanted the cores: each of the ~100 parallel regions of an update waits
# for a thread the scheduler has given away (docs/results.md, learner throughput). setdefault: a user's own
# OMP_WAIT_POLICY wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
