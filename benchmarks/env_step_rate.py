"""Step rate of each of the paper's tasks against FetchPush-v4, in one run.

    python benchmarks/env_step_rate.py [--steps 5000] [--seed 0]

Each env takes the same number of uniformly random actions, resetting when an episode ends (50 steps), so reset
cost counts: FetchThrowBall's reset takes 10 physics steps of its own (the random walk with the ball held). The
envs are built by `dcrl.core.envs.make_env`, i.e. with gymnasium's wrappers, as the actors use them. Reported: steps per
second (wall clock, construction excluded) and the ratio to FetchPush-v4's rate. The envs are measured in turn,
`--repeats` rounds, and each keeps its best round: on a shared machine that is the least disturbed one.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dcrl.core.envs import make_env, task_spec

BASELINE_ID = "FetchPush-v4"
PAPER_TASK_IDS = (
    "dcrl/FetchPushObstacle-v0",
    "dcrl/FetchPnPInAir-v0",
    "dcrl/FetchPnPObstacle-v0",
    "dcrl/FetchThrowBall-v0",
)


def steps_per_second(env_id: str, steps: int, seed: int) -> float:
    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(steps, task_spec(env_id).action_dim)).astype(np.float32)
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5000, help="steps per env (a multiple of 50: whole episodes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="rounds over all envs; each env keeps its best")
    args = parser.parse_args()

    env_ids = (BASELINE_ID, *PAPER_TASK_IDS)
    best = dict.fromkeys(env_ids, 0.0)
    for _ in range(args.repeats):
        for env_id in env_ids:
            best[env_id] = max(best[env_id], steps_per_second(env_id, args.steps, args.seed))

    print(f"{args.steps} random steps per env, best of {args.repeats} rounds")
    print(f"{'env':<28} {'steps/s':>9} {'ratio':>6}")
    for env_id in env_ids:
        print(f"{env_id:<28} {best[env_id]:>9.0f} {best[env_id] / best[BASELINE_ID]:>6.2f}")


if __name__ == "__main__":
    main()
