"""Where bf16 loses precision in a DDPG update, measured on a real run's replay and weights.

A bf16 learner computes each gradient step with rounding errors an fp32 one does not make; whether they matter for
learning depends on how large they are against what the step is about: the TD errors the critic regresses on, and
the noise that drawing one batch rather than another puts into every gradient anyway. This script loads a run's
learner (its weights at one learner checkpoint, its replay from the resume checkpoint) and measures, on batches the
learner draws from that replay:

1. One step, against an fp64 reference of the same step: the error of Q, of the target and of the TD error in units
   of the mean |TD error|, and the cosine similarity of the critic's and the actor's gradients with the fp64 ones.
   The scale they are read against: the cosine between the fp64 gradients of two different batches.
2. Many steps from the same state on the same batches: how far the actor's actions and the critic's Q on fixed
   probe states drift from the fp32 run's, against how far an fp32 run on other batches drifts.

Each measurement runs for fp32, for the shipped bf16 step (`DDPG.train_step` under `ddpg.precision = bf16`), and for
bf16 steps with one part kept in fp32: the target pass, the critic's pass on the replay's actions, the actor loss's
pass (the actor and the critic on its actions), or every network's first layer (the inputs' rounding). A variant
with every part in bf16 is checked to equal the shipped step bit for bit, so the variants measure the shipped code.

    python benchmarks/bf16_fidelity.py --run runs/precision/FetchPush-v4-her-s0 --at 200000 \\
        --out benchmarks/results/bf16_fidelity/fetchpush_her_s0_200k.txt
"""

from __future__ import annotations

import dcrl  # noqa: F401  (first: it chooses the OpenMP wait policy, which torch reads once, when it loads)

# isort: split
import argparse
import contextlib
import copy
import sys
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from common import save

from dcrl.core.agent.networks import MAX_ACTION, MLP
from dcrl.core.config import RunConfig
from dcrl.core.device import Precision
from dcrl.services.learner import Learner
from dcrl.services.learner.ddpg import DDPG, TensorBatch
from dcrl.services.learner.loop import TrainingLoop


@dataclass(frozen=True)
class Variant:
    """Which passes of a gradient step run under the bf16 autocast (all False: fp32)."""

    name: str
    target: bool = True
    critic: bool = True
    actor: bool = True
    first_layer_fp32: bool = False


VARIANTS = (
    Variant("fp32", target=False, critic=False, actor=False),
    Variant("bf16"),
    Variant("bf16, target fp32", target=False),
    Variant("bf16, critic pass fp32", critic=False),
    Variant("bf16, actor loss fp32", actor=False),
    Variant("bf16, first layers fp32", first_layer_fp32=True),
)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a run folder with checkpoints/resume.pt")
    parser.add_argument("--at", type=int, required=True, help="env steps of the learner checkpoint to start from")
    parser.add_argument("--batches", type=int, default=8, help="batches of the one-step measurement")
    parser.add_argument("--steps", type=int, default=200, help="gradient steps of the drift measurement")
    parser.add_argument("--probes", type=int, default=4096, help="probe transitions the drift is measured on")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="also write the report here")
    return parser.parse_args()


def load_learner(run: Path, at: int) -> Learner:
    """The run's learner: config and replay from its resume checkpoint, weights from its checkpoint at `at`."""
    checkpoints = run / "checkpoints"
    resume = torch.load(checkpoints / "resume.pt", weights_only=False)
    config = RunConfig.from_dict(resume["config"])
    config = replace(config, device="cpu", ddpg=replace(config.ddpg, precision=Precision.BF16))
    loop = TrainingLoop(config, None)
    loop.load_state_dict(resume, checkpoints)
    loop.close()
    weights = torch.load(checkpoints / f"step_{at:09d}.pt", weights_only=False)
    loop.learner.ddpg.load_state_dict(weights["ddpg"])
    return loop.learner


@contextlib.contextmanager
def autocast(enabled: bool) -> Iterator[None]:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
        yield


@contextlib.contextmanager
def first_layers_fp32() -> Iterator[None]:
    """Every MLP's first linear layer computes in fp32 (the normalized inputs and the action are not rounded)."""
    shipped = MLP.forward

    def forward(self: MLP, inputs: torch.Tensor) -> torch.Tensor:
        first, *hidden, output = self
        with torch.autocast("cpu", enabled=False):
            features = first(inputs.float())
        for layer in hidden:
            features = layer(features)
        with torch.autocast("cpu", enabled=False):
            return output(features.float())

    MLP.forward = forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        MLP.forward = shipped  # type: ignore[method-assign]


def losses(ddpg: DDPG, batch: TensorBatch, variant: Variant) -> tuple[torch.Tensor, ...]:
    """DDPG.train_step's forward passes and losses, each pass under bf16 or not as `variant` says."""
    norm = ddpg.observation_normalizer.normalize_tensor
    observation, next_observation = norm(batch.observation), norm(batch.next_observation)
    goal = ddpg.goal_normalizer.normalize_tensor(batch.goal)
    layers = first_layers_fp32() if variant.first_layer_fp32 else contextlib.nullcontext()
    with layers:
        with torch.no_grad(), autocast(variant.target):
            next_q = ddpg.target_critic(next_observation, goal, ddpg.target_actor(next_observation, goal))
            target_q = torch.clamp_(batch.reward + ddpg.config.gamma * next_q, -ddpg.clip_return, 0.0)
        with autocast(variant.critic):
            q = ddpg.critic(observation, goal, batch.action)
        with autocast(variant.actor):
            policy_action = ddpg.actor(observation, goal)
            policy_q = ddpg.critic(observation, goal, policy_action)
    critic_loss = torch.mean(torch.square(q - target_q))
    actor_loss = -torch.mean(policy_q) + ddpg.config.action_l2 * torch.mean(torch.square(policy_action / MAX_ACTION))
    return q, target_q, critic_loss, actor_loss


def gradients(ddpg: DDPG, batch: TensorBatch, variant: Variant) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Q, target, critic gradient, actor gradient) as flat vectors, for the variant's step on `batch`."""
    q, target_q, critic_loss, actor_loss = losses(ddpg, batch, variant)
    critic_grad = torch.autograd.grad(critic_loss, list(ddpg.critic.parameters()))
    actor_grad = torch.autograd.grad(actor_loss, list(ddpg.actor.parameters()))
    flat = lambda grads: torch.cat([g.reshape(-1) for g in grads]).double()  # noqa: E731
    return torch.stack((q.double().detach(), target_q.double())), flat(critic_grad), flat(actor_grad)


def step(ddpg: DDPG, batch: TensorBatch, variant: Variant) -> None:
    """One gradient step as `DDPG.train_step` takes it (both optimizers, the target update when due)."""
    _, _, critic_loss, actor_loss = losses(ddpg, batch, variant)
    ddpg.apply_losses(critic_loss, actor_loss)


def as_fp64(ddpg: DDPG) -> DDPG:
    reference = copy.deepcopy(ddpg)
    for network in (reference.actor, reference.critic, reference.target_actor, reference.target_critic):
        network.double()
    for normalizer in (reference.observation_normalizer, reference.goal_normalizer):
        for name, value in vars(normalizer).items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                setattr(normalizer, name, value.double())
    return reference


def fp64_batch(batch: TensorBatch) -> TensorBatch:
    return TensorBatch(*(tensor.double() for tensor in batch))


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.dot(a, b) / (a.norm() * b.norm()))


def check_shipped(ddpg: DDPG, batch: TensorBatch) -> None:
    """The all-bf16 variant's step equals `DDPG.train_step` under bf16 bit for bit (and fp32's under fp32)."""
    for precision, variant in ((Precision.BF16, VARIANTS[1]), (Precision.FP32, VARIANTS[0])):
        shipped, ours = copy.deepcopy(ddpg), copy.deepcopy(ddpg)
        shipped.precision = precision
        shipped.train_step(batch)
        step(ours, batch, variant)
        for a, b in zip(shipped.actor.parameters(), ours.actor.parameters(), strict=True):
            if not torch.equal(a, b):
                raise SystemExit(f"the {variant.name} variant is not the shipped step: this script needs updating")


def one_step(learner: Learner, batches: list[TensorBatch], out: list[str]) -> None:
    ddpg = learner.ddpg
    reference = as_fp64(ddpg)
    exact = [gradients(reference, fp64_batch(batch), VARIANTS[0]) for batch in batches]
    noise_critic = np.mean([cosine(exact[i][1], exact[i + 1][1]) for i in range(len(batches) - 1)])
    noise_actor = np.mean([cosine(exact[i][2], exact[i + 1][2]) for i in range(len(batches) - 1)])
    td = np.mean([float((values[0] - values[1]).abs().mean()) for values, _, _ in exact])
    mean_q = np.mean([float(values[0].mean()) for values, _, _ in exact])
    out.append(f"mean Q {mean_q:.3f}, mean |TD error| {td:.4f} (fp64, {len(batches)} batches)")
    out.append(f"scale: cosine of two batches' fp64 gradients: critic {noise_critic:.3f}, actor {noise_actor:.3f}")
    out.append("")
    out.append(
        f"{'variant':26} {'|dQ|/|TD|':>10} {'|dtgt|/|TD|':>12} {'|dTD|/|TD|':>11} "
        f"{'cos critic':>11} {'cos actor':>10} {'|g|/|g64| actor':>16}"
    )
    for variant in VARIANTS:
        rows = []
        for batch, (values64, critic64, actor64) in zip(batches, exact, strict=True):
            values, critic, actor = gradients(ddpg, batch, variant)
            td64 = (values64[0] - values64[1]).abs().mean()
            error = values - values64
            rows.append(
                (
                    float(error[0].abs().mean() / td64),
                    float(error[1].abs().mean() / td64),
                    float((error[0] - error[1]).abs().mean() / td64),
                    cosine(critic, critic64),
                    cosine(actor, actor64),
                    float(actor.norm() / actor64.norm()),
                )
            )
        m = np.mean(rows, axis=0)
        out.append(f"{variant.name:26} {m[0]:10.4f} {m[1]:12.4f} {m[2]:11.4f} {m[3]:11.5f} {m[4]:10.5f} {m[5]:16.4f}")


def drift(learner: Learner, steps: int, probes: int, out: list[str]) -> None:
    """Actions and Q on probe states after `steps` steps of each variant, against fp32's after the same steps."""
    batches = [learner.ddpg.to_device(batch) for batch in learner.sample_batches(steps)]
    others = [learner.ddpg.to_device(batch) for batch in learner.sample_batches(steps)]
    probe = learner.ddpg.to_device(learner.sample_batches(1)[0]).rows(0, probes)
    start = learner.ddpg

    def trained(variant: Variant, stream: list[TensorBatch]) -> tuple[torch.Tensor, torch.Tensor]:
        ddpg = copy.deepcopy(start)
        for batch in stream:
            step(ddpg, batch, variant)
        with torch.no_grad():
            observation = ddpg.observation_normalizer.normalize_tensor(probe.observation)
            goal = ddpg.goal_normalizer.normalize_tensor(probe.goal)
            return ddpg.actor(observation, goal), ddpg.critic(observation, goal, probe.action)

    with torch.no_grad():
        observation = start.observation_normalizer.normalize_tensor(probe.observation)
        goal = start.goal_normalizer.normalize_tensor(probe.goal)
        action0, q0 = start.actor(observation, goal), start.critic(observation, goal, probe.action)
    action32, q32 = trained(VARIANTS[0], batches)
    action_other, q_other = trained(VARIANTS[0], others)
    moved_action = float((action32 - action0).abs().mean())
    moved_q = float((q32 - q0).abs().mean())
    out.append(
        f"after {steps} steps of fp32 the actions moved {moved_action:.4f} and Q {moved_q:.4f} (mean abs, "
        f"{probes} probes)"
    )
    out.append(f"{'run, against fp32 on the same batches':40} {'|da|':>8} {'|dQ|':>8} {'mean Q - fp32':>14}")
    out.append(
        f"{'fp32 on other batches (the scale)':40} {float((action_other - action32).abs().mean()):8.4f} "
        f"{float((q_other - q32).abs().mean()):8.4f} {float((q_other - q32).mean()):14.4f}"
    )
    for variant in VARIANTS[1:]:
        action, q = trained(variant, batches)
        out.append(
            f"{variant.name:40} {float((action - action32).abs().mean()):8.4f} {float((q - q32).abs().mean()):8.4f} "
            f"{float((q - q32).mean()):14.4f}"
        )


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    learner = load_learner(args.run, args.at)
    config = learner.config
    out = [
        f"run {args.run} ({config.task.env_id}, {config.curriculum.strategy.value}), weights at {args.at:,} env steps,"
        f" replay of {learner.buffer.episodes_stored:,} episodes; batch {config.ddpg.batch_size}"
        f" + {learner.augmented_per_batch} augmented; torch {torch.__version__}, {args.threads} thread(s)",
        "",
        "one step, against fp64:",
    ]
    batches = [learner.ddpg.to_device(batch) for batch in learner.sample_batches(args.batches)]
    check_shipped(learner.ddpg, batches[0])
    one_step(learner, batches, out)
    out += ["", "drift:"]
    drift(learner, args.steps, args.probes, out)
    report = "\n".join(out)
    print(report)
    save(args.out, f"$ python {' '.join(sys.argv)}\n\n{report}")


if __name__ == "__main__":
    main()
