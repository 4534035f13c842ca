"""The foundation every layer imports: data types, settings and RunConfig, presets, tasks and envs, the agent's
model and rollout, run folders and checkpoints. No Zenoh, no processes (docs/architecture.md)."""
