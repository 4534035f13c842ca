"""Learner throughput: `Learner.update_many` against a bare torch loop over the same networks, per device and threads.

`Learner.update_many(n)` samples from a filled replay buffer, relabels with HER, adds augmented transitions,
computes the rewards, copies the batches to the device, normalizes, takes both gradient steps, updates the targets
when due and brings the summed losses to the host once. The bare loop does only the networks' torch part, the same
math on pre-made random tensors of the same batch size already on the device, with the same optimizers and target
schedule. Their ratio is the cost of everything that is not the networks' torch.

A third contender, prefetch, is `update_many` with the next batch sampled (and copied to the device) on a background
thread while the current gradient step runs; the Learner does not ship it unless it pays (docs/results.md).

Every contender runs at every thread count and precision (and on cuda when torch sees a GPU) in alternating rounds
inside one process, so a machine shared with other work slows all of them alike; each ratio is the median of its
per-round ratios, each rate the median round.

The limit: the FLOPs of one update per transition are counted from the networks' linear layers (forward, the
backward each loss needs), and the peak is that of a plain matrix product of the hidden layers' shape at the same
batch, timed in the same rounds in each precision; a contender's share of the peak is its samples/s times the FLOPs
per sample over the peak.

    python benchmarks/learner_throughput.py --batch-size 4096 --augmented 2048 --threads 1 2 \\
        --precision fp32 bf16 --out benchmarks/results/learner_throughput/paper_batch.txt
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
from common import save

from dcrl.core.config import CurriculumConfig, DDPGConfig, ReplayConfig, RunConfig
from dcrl.core.data import Episode
from dcrl.core.device import Precision, resolve_precision
from dcrl.core.envs import TaskSpec, make_reward_function
from dcrl.services.learner import DDPG, Learner
from dcrl.services.learner.ddpg import TensorBatch, mean_metrics


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=40, help="timed updates per contender and setting")
    parser.add_argument("--batch-size", type=int, default=4096, help="HER transitions per update (ddpg.batch_size)")
    parser.add_argument("--augmented", type=int, default=2048, help="augmented transitions per update on top")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch.set_num_threads values")
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when torch sees a GPU")
    parser.add_argument(
        "--precision", nargs="+", default=["fp32"], choices=[p.value for p in Precision], help="ddpg.precision values"
    )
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


def build_learner(args: argparse.Namespace, device: str, precision: str) -> Learner:
    config = RunConfig(
        env_id="FetchPush-v4",
        seed=args.seed,
        ddpg=DDPGConfig(batch_size=args.batch_size, precision=Precision(precision)),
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
        with ddpg.forward_precision():
            with torch.no_grad():
                next_q = ddpg.target_critic(next_observation, goal, ddpg.target_actor(next_observation, goal))
                target_q = torch.clamp(reward + gamma * next_q, -clip_return, 0.0)
            q = ddpg.critic(observation, goal, action)
            policy_action = ddpg.actor(observation, goal)
            policy_q = ddpg.critic(observation, goal, policy_action)
        critic_loss = torch.mean(torch.square(q - target_q))
        actor_loss = -torch.mean(policy_q) + action_l2 * torch.mean(torch.square(policy_action))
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


def linear_shapes(network: torch.nn.Module) -> list[tuple[int, int]]:
    """(inputs, outputs) of each linear layer, in order."""
    return [
        (layer.in_features, layer.out_features) for layer in network.modules() if isinstance(layer, torch.nn.Linear)
    ]


def update_flops_per_sample(ddpg: DDPG) -> int:
    """FLOPs (2 per multiply-add) of one DDPG update per transition, from the linear layers of its passes.

    A linear layer of n inputs and m outputs costs 2nm forward, 2nm for its weights' gradient and 2nm for its
    inputs' gradient. DDPG.train_step runs the target actor and target critic forward; the critic forward and
    backward (weights, and inputs from its second layer on); the actor forward, the critic forward on its action and
    the actor loss's backward, which goes through the critic's inputs (every layer, down to the action) without its
    weights, then through the actor's weights and inputs from its second layer on.
    """

    def passes(shapes: list[tuple[int, int]]) -> int:
        return sum(2 * n * m for n, m in shapes)

    actor, critic = linear_shapes(ddpg.actor), linear_shapes(ddpg.critic)
    actor_flops = 3 * passes(actor) + passes(actor[1:])  # target forward, forward, weights; inputs from layer 2
    critic_flops = 5 * passes(critic) + passes(critic[1:])  # target, critic loss, weights, on pi, to the action
    return actor_flops + critic_flops


def matmul_peak(rows: int, width: int, device: str, precision: Precision) -> Callable[[], None]:
    """One (rows x width) @ (width x width) product in `precision`, the shape of a hidden layer at this batch."""
    dtype = torch.bfloat16 if precision is Precision.BF16 else torch.float32
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(rows, width, generator=generator).to(device, dtype)
    right = torch.randn(width, width, generator=generator).to(device, dtype)
    result = torch.empty(rows, width, device=device, dtype=dtype)

    def run() -> None:
        for _ in range(MATMULS_PER_ROUND):
            torch.mm(left, right, out=result)
        if device.startswith("cuda"):
            torch.cuda.synchronize(device)

    return run


MATMULS_PER_ROUND = 50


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


Key = tuple[str, str, int, str]
"""(device, precision, threads, contender)."""
PEAK = "matmul peak"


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

    contenders: dict[Key, Callable[[], object]] = {}
    rows, flops_per_sample, width = 0, 0, 0
    precisions: dict[str, list[str]] = {}
    for device in devices:
        precisions[device] = []
        for requested in args.precision:
            precision = resolve_precision(Precision(requested), device).value
            if precision in precisions[device]:
                continue
            precisions[device].append(precision)
            print(f"filling a {device} {precision} learner's replay with {args.episodes} synthetic episodes ...")
            learner = build_learner(args, device, precision)
            rows = len(learner.sample_batch())
            task = learner.task
            bare = DDPG(task, learner.config.ddpg, seed=args.seed + 1, device=device)
            flops_per_sample, width = update_flops_per_sample(bare), learner.config.ddpg.hidden_size
            rng = np.random.default_rng(args.seed)
            shapes = [(rows, task.observation_dim), (rows, task.action_dim), (rows,), (rows, task.observation_dim)]
            shapes.append((rows, task.goal_dim))  # in bare_torch_step's order
            tensors = tuple(torch.from_numpy(rng.normal(0.0, 1.0, s).astype(np.float32)).to(device) for s in shapes)
            bare_step = bare_torch_step(bare, tensors, list(bare.actor.parameters()))
            peak = matmul_peak(rows, width, device, Precision(precision))
            for threads in args.threads:  # the same contenders at each thread count: timed_round sets the threads
                for name, run in device_contenders(learner, bare_step, executor, per_round).items():
                    contenders[(device, precision, threads, name)] = run
                contenders[(device, precision, threads, PEAK)] = peak

    def timed_round(key: Key) -> float:
        """Seconds per update, or per matrix product for the peak."""
        torch.set_num_threads(key[2])
        start = time.perf_counter()
        contenders[key]()
        return (time.perf_counter() - start) / (MATMULS_PER_ROUND if key[3] == PEAK else per_round)

    for key in contenders:  # warm-up: allocator, caches, kernels, thread pools
        timed_round(key)
    seconds: dict[Key, list[float]] = {key: [] for key in contenders}
    for _ in range(args.rounds):
        for key in contenders:
            seconds[key].append(timed_round(key))
    executor.shutdown()

    def ratio(numerator: Key, denominator: Key) -> float:
        """Median over rounds of seconds[denominator] / seconds[numerator]: a rate ratio measured side by side."""
        return statistics.median(d / n for n, d in zip(seconds[numerator], seconds[denominator], strict=True))

    def peak_flops(device: str, precision: str, threads: int) -> float:
        return 2 * rows * width * width / statistics.median(seconds[(device, precision, threads, PEAK)])

    out(
        f"\nFetchPush-v4, {rows} transitions per update ({args.batch_size} HER + {rows - args.batch_size} augmented), "
        f"3 x {width} networks, {args.rounds} rounds of {per_round} updates per contender, 1e6 transitions stored; "
        "samples/s counts every transition of an update; % peak: samples/s x FLOPs per sample over the matmul peak "
        "of the same precision and threads\n"
    )
    header = ("updates/s", "samples/s", "ms/update", "vs bare", "% peak")
    out(
        f"{'device':<8}{'prec':<6}{'threads':>8}  {'contender':<22}{header[0]:>10}{header[1]:>11}{header[2]:>11}"
        f"{header[3]:>9}{header[4]:>8}"
    )
    for key in contenders:
        device, precision, threads, name = key
        if name == PEAK:
            continue
        value = statistics.median(seconds[key])
        versus = ratio(key, (device, precision, threads, "bare torch loop"))
        # Sampling computes no network, so it has no share of the matmul peak.
        share = 100 * rows / value * flops_per_sample / peak_flops(device, precision, threads)
        shown = "-" if "sampling" in name else f"{share:.1f}"
        out(
            f"{device:<8}{precision:<6}{threads:>8}  {name:<22}{1 / value:>10.2f}{rows / value:>11.0f}"
            f"{1e3 * value:>11.1f}{versus:>9.3f}{shown:>8}"
        )
    out()
    out(f"FLOPs per sample of one update, counted from the layer shapes: {flops_per_sample:,}")
    for device in devices:
        for precision in precisions[device]:
            for threads in args.threads:
                out(
                    f"{device} {precision}, {threads} thread(s): matmul peak ({rows} x {width} @ {width} x {width}) "
                    f"{peak_flops(device, precision, threads) / 1e9:.1f} GFLOP/s"
                )
    full, bare_name, prefetched = f"update_many({per_round})", "bare torch loop", "  with prefetch"
    for device in devices:
        for precision in precisions[device]:
            for threads in args.threads:
                versus_bare = ratio((device, precision, threads, full), (device, precision, threads, bare_name))
                versus_full = ratio((device, precision, threads, prefetched), (device, precision, threads, full))
                out(
                    f"{device} {precision}, {threads} thread(s): update_many / bare {versus_bare:.3f}, "
                    f"prefetch / update_many {versus_full:.3f}"
                )
            first = args.threads[0]
            for threads in args.threads[1:]:
                learner_scaling = ratio((device, precision, threads, full), (device, precision, first, full))
                bare_scaling = ratio((device, precision, threads, bare_name), (device, precision, first, bare_name))
                out(
                    f"{device} {precision}, {threads} threads / {first}: update_many {learner_scaling:.3f}, "
                    f"bare loop {bare_scaling:.3f}"
                )
        reference = precisions[device][0]
        for precision in precisions[device][1:]:
            for threads in args.threads:
                for name in (full, bare_name):
                    speedup = ratio((device, precision, threads, name), (device, reference, threads, name))
                    label = "update_many" if name == full else "bare loop"
                    out(f"{precision} / {reference} {label}, {threads} thread(s): {speedup:.2f}")
    out(f"load average at end (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    save(args.out, "\n".join(out.lines))


if __name__ == "__main__":
    main()
