"""Learner throughput: `Learner.update_many` against a bare torch loop over the same networks, per device and threads.

`Learner.update_many(n)` samples from a filled replay buffer, relabels with HER, adds augmented transitions,
computes the rewards, copies the batches to the device, normalizes, takes both gradient steps, updates the targets
when due and brings the summed losses to the host once. The bare loop does only the networks' torch part, the same
math on pre-made random tensors of the same batch size already on the device, with the same optimizers and target
schedule. Their ratio is the cost of everything that is not the networks' torch.

A third contender, prefetch, is `update_many` with the next batch sampled (and copied to the device) on a background
thread while the current gradient step runs; the Learner does not ship it unless it pays (docs/results.md).

Every contender runs at every thread count (and on cuda when torch sees a GPU) in alternating rounds inside one
process, so a machine shared with other work slows all of them alike; each ratio is the median of its per-round
ratios, each rate the median round.

    python benchmarks/learner_throughput.py --batch-size 4096 --augmented 2048 --threads 1 2 \\
        --out benchmarks/results/learner_throughput/paper_batch.txt
"""

from __future__ import annotations

import dcrl  # first: it chooses the OpenMP wait policy, which torch's OpenMP reads once, when torch loads

# isort: split
import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from dcrl.config import CurriculumConfig, DDPGConfig, ReplayConfig, RunConfig
from dcrl.data import Episode
from dcrl.envs import TaskSpec, make_reward_function
from dcrl.services.learner import DDPG, Learner
from dcrl.services.learner.ddpg import TensorBatch, mean_metrics


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=40, help="timed updates per contender and setting")
    parser.add_argument("--batch-size", type=int, default=4096, help="HER transitions per update (ddpg.batch_size)")
    parser.add_argument("--augmented", type=int, default=2048, help="augmented transitions per update on top")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch.set_num_threads values")
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when torch sees a GPU")
    parser.add_argument("--episodes", type=int, default=20_000, help="synthetic episodes in the replay buffer")
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds the updates are split into")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the output to this file")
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


def build_learner(args: argparse.Namespace, device: str) -> Learner:
    config = RunConfig(
        env_id="FetchPush-v4",
        seed=args.seed,
        ddpg=DDPGConfig(batch_size=args.batch_size),
        replay=ReplayConfig(capacity=1_000_000),
        curriculum=CurriculumConfig(augmented_transitions=args.augmented),
        device=device,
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


def prefetching_update_many(learner: Learner, executor: ThreadPoolExecutor) -> Callable[[int], object]:
    """`update_many(n)` with batch i + 1 drawn and sent to the device on `executor` while step i runs.

    The draws stay in order on one worker thread, so the batches are those of n draws of one batch each.
    """
    ddpg = learner.ddpg

    def draw() -> TensorBatch:
        return ddpg.to_device(learner.sample_batches(1)[0])

    def run(n: int) -> object:
        totals = torch.zeros(3, device=ddpg.device)
        pending = executor.submit(draw)
        for i in range(n):
            batch = pending.result()
            if i + 1 < n:
                pending = executor.submit(draw)
            totals += ddpg.train_step(batch)
        return mean_metrics(totals, n)

    return run


def device_contenders(
    learner: Learner, bare_step: Callable[[], None], executor: ThreadPoolExecutor, per_round: int
) -> dict[str, Callable[[], object]]:
    """What one round times on the learner's device; every contender ends with its device's work done."""
    prefetch = prefetching_update_many(learner, executor)
    device = learner.ddpg.device

    def bare_loop() -> None:
        for _ in range(per_round):
            bare_step()
        if device.type == "cuda":  # update_many ends with a copy to the host; the bare loop must wait too
            torch.cuda.synchronize(device)

    return {
        f"update_many({per_round})": lambda: learner.update_many(per_round),
        "  with prefetch": lambda: prefetch(per_round),
        "bare torch loop": bare_loop,
        "  sampling alone": lambda: learner.sample_batches(per_round),
    }


OPENMP_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
"""Printed with the results: how OpenMP threads wait decides 2-thread rates on a shared machine."""


class Output:
    """Print, and keep the lines for --out."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def __call__(self, line: str = "") -> None:
        print(line, flush=True)
        self.lines.append(line)


def main() -> None:
    args = parse_args()
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    out = Output()
    out(f"$ python {' '.join(sys.argv)}")
    out(f"load average at start (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    openmp = ", ".join(f"{name}={os.environ[name]}" for name in OPENMP_VARIABLES if name in os.environ)
    group = Path("/proc/self/autogroup").read_text().strip() if Path("/proc/self/autogroup").exists() else "none"
    out(f"dcrl {dcrl.__version__}, torch {torch.__version__}, {openmp}, scheduler group {group}")
    per_round = max(1, args.updates // args.rounds)
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="prefetch")

    contenders: dict[tuple[str, int, str], Callable[[], object]] = {}
    rows = 0
    for device in devices:
        print(f"filling a {device} learner's replay with {args.episodes} synthetic FetchPush-v4 episodes ...")
        learner = build_learner(args, device)
        rows = len(learner.sample_batch())
        task = learner.task
        bare = DDPG(task, learner.config.ddpg, seed=args.seed + 1, device=device)
        rng = np.random.default_rng(args.seed)
        shapes = [(rows, task.observation_dim), (rows, task.action_dim), (rows,), (rows, task.observation_dim)]
        shapes.append((rows, task.goal_dim))  # in bare_torch_step's order
        tensors = tuple(torch.from_numpy(rng.normal(0.0, 1.0, s).astype(np.float32)).to(device) for s in shapes)
        bare_step = bare_torch_step(bare, tensors, list(bare.actor.parameters()))
        for threads in args.threads:  # the same contenders at each thread count: timed_round sets the threads
            for name, run in device_contenders(learner, bare_step, executor, per_round).items():
                contenders[(device, threads, name)] = run

    def timed_round(key: tuple[str, int, str]) -> float:
        torch.set_num_threads(key[1])
        start = time.perf_counter()
        contenders[key]()
        return (time.perf_counter() - start) / per_round

    for key in contenders:  # warm-up: allocator, caches, kernels, thread pools
        timed_round(key)
    seconds: dict[tuple[str, int, str], list[float]] = {key: [] for key in contenders}
    for _ in range(args.rounds):
        for key in contenders:
            seconds[key].append(timed_round(key))
    executor.shutdown()

    def ratio(numerator: tuple[str, int, str], denominator: tuple[str, int, str]) -> float:
        """Median over rounds of seconds[denominator] / seconds[numerator]: a rate ratio measured side by side."""
        return statistics.median(d / n for n, d in zip(seconds[numerator], seconds[denominator], strict=True))

    out(
        f"\nFetchPush-v4, {rows} transitions per update ({args.batch_size} HER + {rows - args.batch_size} augmented), "
        f"3 x 256 networks, {args.rounds} rounds of {per_round} updates per contender, 1e6 transitions stored; "
        "samples/s counts every transition of an update\n"
    )
    header = ("updates/s", "samples/s", "ms/update", "vs bare")
    out(f"{'device':<8}{'threads':>8}  {'contender':<22}{header[0]:>10}{header[1]:>11}{header[2]:>11}{header[3]:>9}")
    for device, threads, name in contenders:
        value = statistics.median(seconds[(device, threads, name)])
        versus = ratio((device, threads, name), (device, threads, "bare torch loop"))
        out(
            f"{device:<8}{threads:>8}  {name:<22}{1 / value:>10.2f}{rows / value:>11.0f}{1e3 * value:>11.1f}"
            f"{versus:>9.3f}"
        )
    full, bare_name, prefetched = f"update_many({per_round})", "bare torch loop", "  with prefetch"
    out()
    for device in devices:
        for threads in args.threads:
            versus_bare = ratio((device, threads, full), (device, threads, bare_name))
            versus_full = ratio((device, threads, prefetched), (device, threads, full))
            out(
                f"{device}, {threads} thread(s): update_many / bare {versus_bare:.3f}, "
                f"prefetch / update_many {versus_full:.3f}"
            )
        first = args.threads[0]
        for threads in args.threads[1:]:
            learner_scaling = ratio((device, threads, full), (device, first, full))
            bare_scaling = ratio((device, threads, bare_name), (device, first, bare_name))
            out(
                f"{device}, {threads} threads / {first}: update_many {learner_scaling:.3f}, "
                f"bare loop {bare_scaling:.3f}"
            )
    out(f"load average at end (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(out.lines) + "\n")


if __name__ == "__main__":
    main()
