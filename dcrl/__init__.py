"""dcrl: density-based curriculum for multi-goal reinforcement learning with sparse rewards."""

__version__ = "0.1.0"
