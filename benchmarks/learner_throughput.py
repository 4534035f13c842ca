"""Learner throughput: the full `Learner.update()` against a bare torch loop over the same networks.

`Learner.update()` samples from a filled replay buffer, relabels with HER, adds augmented transitions, computes the
rewards, normalizes, takes both gradient steps and updates the targets when due. The bare loop does only the torch
part, the same math on pre-made random tensors of the same batch size, with the same optimizers and target schedule.
The ratio of the two rates is the cost of everything that is not torch. Both run side by side in one process, in
alternating rounds, so a busy machine slows both alike.

    python benchmarks/learner_throughput.py --updates 400 --batch-size 256 --threads 1
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from dcrl.config import CurriculumConfig, DDPGConfig, ReplayConfig, RunConfig
from dcrl.data import Episode
from dcrl.envs import TaskSpec, make_reward_function
from dcrl.services.learner import DDPG, Learner


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=400, help="timed updates per side (after a warm-up)")
    parser.add_argument("--batch-size", type=int, default=256, help="HER transitions per update (ddpg.batch_size)")
    parser.add_argument("--augmented", type=int, default=128, help="augmented transitions per update on top")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--episodes", type=int, default=20_000, help="synthetic episodes in the replay buffer")
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds the updates are split into")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def synthetic_episode(rng: np.random.Generator, task: TaskSpec) -> Episode:
    """An episode with FetchPush-v4's shapes and plausible scales (the learner does not care what it means)."""
    steps = task.max_episode_steps
    centre = np.array([1.3, 0.75, 0.42])
    # A block that drifts a little over the episode, so HER relabels reach both rewards.
    drift = np.cumsum(rng.normal(0.0, 0.01, (steps + 1, task.goal_dim)), axis=0)
    goal = (centre + rng.uniform(-0.15, 0.15, task.goal_dim)).astype(np.float32)
    return Episode(
        observation=rng.normal(0.0, 1.0, (steps + 1, task.observation_dim)).astype(np.float32),
        achieved_goal=(centre + drift).astype(np.float32),
        action=rng.uniform(-1.0, 1.0, (steps, task.action_dim)).astype(np.float32),
        goal=goal,
        desired_goal=goal.copy(),
        success=False,
        exploration=False,
        policy_version=0,
    )


def build_learner(args: argparse.Namespace) -> Learner:
    config = RunConfig(
        env_id="FetchPush-v4",
        seed=args.seed,
        ddpg=DDPGConfig(batch_size=args.batch_size),
        replay=ReplayConfig(capacity=1_000_000),
        curriculum=CurriculumConfig(augmented_transitions=args.augmented),
    )
    learner = Learner(config, make_reward_function(config.env_id))
    rng = np.random.default_rng(args.seed)
    for _ in range(args.episodes):
        learner.add_episode(synthetic_episode(rng, learner.task))
    # B_ag u B_aug: 256 + 128 goals near the achieved ones, as the curriculum would publish.
    goals = learner.buffer.achieved_goal[rng.integers(0, learner.buffer.episodes_stored, 384), -1]
    learner.set_augmentation_goals(goals + rng.normal(0.0, 0.03, goals.shape).astype(np.float32))
    return learner


def bare_torch_step(
    ddpg: DDPG, tensors: tuple[torch.Tensor, ...], actor_parameters: list[torch.Tensor]
) -> Callable[[], None]:
    """One DDPG step on ready tensors: the same networks, losses, optimizers and target schedule as DDPG.update."""
    observation, action, reward, next_observation, goal = tensors
    gamma, clip_return, action_l2 = ddpg.config.gamma, ddpg.clip_return, ddpg.config.action_l2
    step = 0

    def run() -> None:
        nonlocal step
        with torch.no_grad():
            next_q = ddpg.target_critic(next_observation, goal, ddpg.target_actor(next_observation, goal))
            target_q = torch.clamp(reward + gamma * next_q, -clip_return, 0.0)
        critic_loss = torch.mean(torch.square(ddpg.critic(observation, goal, action) - target_q))
        policy_action = ddpg.actor(observation, goal)
        actor_loss = -torch.mean(ddpg.critic(observation, goal, policy_action)) + action_l2 * torch.mean(
            torch.square(policy_action)
        )
        ddpg.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        ddpg.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward(inputs=actor_parameters)
        ddpg.critic_optimizer.step()
        ddpg.actor_optimizer.step()
        step += 1
        if step % ddpg.target_update_interval == 0:
            ddpg.update_target_networks()

    return run


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    print(f"filling the replay buffer with {args.episodes} synthetic FetchPush-v4 episodes ...", flush=True)
    learner = build_learner(args)
    rows = len(learner.sample_batch())

    bare = DDPG(learner.task, learner.config.ddpg, seed=args.seed + 1)
    rng = np.random.default_rng(args.seed)
    task = learner.task
    shapes = {  # in bare_torch_step's order
        "observation": (rows, task.observation_dim),
        "action": (rows, task.action_dim),
        "reward": (rows,),
        "next_observation": (rows, task.observation_dim),
        "goal": (rows, task.goal_dim),
    }
    tensors = tuple(torch.from_numpy(rng.normal(0.0, 1.0, shape).astype(np.float32)) for shape in shapes.values())
    bare_step = bare_torch_step(bare, tensors, list(bare.actor.parameters()))

    per_round = max(1, args.updates // args.rounds)
    contenders: dict[str, Callable[[], object]] = {
        "Learner.update()": lambda: [learner.update() for _ in range(per_round)],
        f"Learner.update_many({per_round})": lambda: learner.update_many(per_round),
        "bare torch loop": lambda: [bare_step() for _ in range(per_round)],
        "  sample_batch() alone": lambda: [learner.sample_batch() for _ in range(per_round)],
    }
    for run in contenders.values():  # warm-up
        run()
    # Alternating rounds, so a machine shared with other work slows every contender alike; the median round of
    # each is robust to the odd round that another process interrupts.
    seconds: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(args.rounds):
        for name, run in contenders.items():
            start = time.perf_counter()
            run()
            seconds[name].append((time.perf_counter() - start) / per_round)
    per_update = {name: statistics.median(times) for name, times in seconds.items()}

    print(
        f"\nFetchPush-v4, {rows} transitions per update ({args.batch_size} HER + {rows - args.batch_size} augmented), "
        f"3 x 256 networks, torch threads {args.threads}, {args.rounds} rounds of {per_round} updates, "
        f"{len(learner.buffer)} transitions stored\n"
    )
    print(f"{'':<28}{'updates/s':>12}{'samples/s':>14}{'ms/update':>12}{'vs bare':>10}")
    bare_seconds = per_update["bare torch loop"]
    for name, value in per_update.items():
        print(f"{name:<28}{1 / value:>12.1f}{rows / value:>14.0f}{1e3 * value:>12.3f}{bare_seconds / value:>10.3f}")
    print(f"\nratio Learner.update() / bare torch loop: {bare_seconds / per_update['Learner.update()']:.3f}")


if __name__ == "__main__":
    main()
