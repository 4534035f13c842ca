"""DDPG for goal-conditioned tasks, with the details of openai/baselines HER.

- Critic target r + gamma * Q'(s', pi'(s'), g), clipped to [-1 / (1 - gamma), 0]: rewards are 0 or -1, so no return
  lies outside that range, and clipping keeps early bootstrapping from running away.
- Actor loss -Q(s, pi(s), g) + action_l2 * mean((pi(s) / max_action)^2).
- Both losses come from the same parameters (the actor's from the critic before this step's critic update), as
  baselines computes both gradients in one pass and then applies them.
- Target networks: target <- polyak * target + (1 - polyak) * online, applied once every `ddpg.target_update_interval`
  updates. We chose baselines' timing, once per cycle of n_batches = 40 updates, because polyak = 0.95 was tuned for
  it: applied after every update, the targets would keep only 0.95^40 ~ 0.13 of themselves per cycle instead of
  0.95. `target_update_interval = 1` is the per-update (Lillicrap et al.) variant, one setting away.
- Observation and goal normalizers are part of the model: they are updated from the new episodes (see
  `update_normalizers`), saved with it and published with the actor's weights.
- Precision (`ddpg.precision`): under bf16 the forward passes of a gradient step run in a bf16 autocast, so the
  hidden layers' matrix products (and their backward) compute in bf16; each network's output layer, the targets, the
  losses, the weights and Adam's state stay fp32 (`MLP`). Acting and snapshots are always fp32.
- Device: networks, optimizers, the normalizers' mean and std and the batches live on `device` (the CPU or a GPU).
  A gradient step never waits for the device: `train_step` returns its losses as a device tensor that the caller
  sums, and only the caller's one `tolist` per bulk of updates, a snapshot or a checkpoint copies to the host.
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from dcrl.core.agent.networks import MAX_ACTION, Actor, Critic, init_weights, weights_to_numpy
from dcrl.core.agent.normalizer import RunningNormalizer
from dcrl.core.config import DDPGConfig
from dcrl.core.data import Episode, PolicySnapshot
from dcrl.core.device import Precision, resolve_precision
from dcrl.core.envs import TaskSpec

from .sampling import TransitionBatch, her_future_goals

_NORMALIZER_STREAM = 1
"""Second seed word of the generator that picks normalizer transitions; distinct from the learner's stream."""


@dataclass(frozen=True)
class UpdateMetrics:
    """Means over `updates` consecutive gradient steps (for a single step, its own values)."""

    critic_loss: float
    actor_loss: float
    mean_q: float
    """Mean online Q(s, a, g) over the batch."""
    updates: int = 1


class TensorBatch(NamedTuple):
    """A `TransitionBatch` as float32 tensors on the learner's device, in the same field order."""

    observation: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_observation: torch.Tensor
    goal: torch.Tensor

    def rows(self, start: int, stop: int) -> TensorBatch:
        """Transitions start..stop-1 as views (no copy)."""
        return TensorBatch(*(tensor[start:stop] for tensor in self))


def mean_metrics(totals: torch.Tensor, updates: int) -> UpdateMetrics:
    """The means of `updates` steps from the sum of their `train_step` results: one copy to the host for all."""
    critic_loss, actor_loss, mean_q = totals.tolist()
    return UpdateMetrics(critic_loss / updates, actor_loss / updates, mean_q / updates, updates)


class DDPG:
    def __init__(
        self,
        task: TaskSpec,
        config: DDPGConfig,
        seed: int,
        relabel_probability: float = 0.8,
        device: torch.device | str = "cpu",
    ) -> None:
        target_update_interval = config.target_update_interval
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval = {target_update_interval}; it must be an integer >= 1")
        if not 0.0 <= relabel_probability <= 1.0:
            raise ValueError(f"relabel_probability = {relabel_probability}; it must lie in [0, 1]")
        self.task = task
        self.config = config
        self.seed = seed
        self.relabel_probability = relabel_probability
        self.target_update_interval = target_update_interval
        self.clip_return = 1.0 / (1.0 - config.gamma)
        self.updates = 0
        self.device = torch.device(device)
        self.precision = resolve_precision(config.precision, str(self.device))
        if self.precision is Precision.TF32:
            # Process-wide, like every torch matmul setting: the learner's process does nothing else.
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True

        dims = (task.observation_dim, task.goal_dim, task.action_dim, config.hidden_size, config.hidden_layers)
        generator = torch.Generator().manual_seed(seed)
        self.actor = Actor(*dims, max_action=MAX_ACTION)
        self.critic = Critic(*dims, max_action=MAX_ACTION)
        # Initialized on the CPU, then moved: the same seed gives the same initial weights on every device.
        init_weights(self.actor, generator)
        init_weights(self.critic, generator)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # fused: one kernel for all parameters; on CPU ~2.4x faster than the default per-tensor loop, same math.
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, fused=True)
        self._actor_parameters: list[torch.Tensor] = list(self.actor.parameters())
        self._online_parameters: list[torch.Tensor] = [*self.actor.parameters(), *self.critic.parameters()]
        self._target_parameters: list[torch.Tensor] = [
            *self.target_actor.parameters(),
            *self.target_critic.parameters(),
        ]

        self.observation_normalizer = RunningNormalizer(
            task.observation_dim, config.normalizer_eps, config.clip_observation, config.normalizer_clip, self.device
        )
        # baselines clips goals with clip_obs too before normalizing them.
        self.goal_normalizer = RunningNormalizer(
            task.goal_dim, config.normalizer_eps, config.clip_observation, config.normalizer_clip, self.device
        )
        self._rng = np.random.default_rng([seed, _NORMALIZER_STREAM])

    def update_normalizers(self, episode: Episode) -> None:
        """Update the normalizers with T HER-relabeled transitions sampled from the new episode.

        This is baselines' store_episode: it samples as many transitions as the episode has, with replacement and
        with the same "future" relabeling as training batches, and updates the observation statistics with their
        observations and the goal statistics with their (mostly relabeled) goals. The goal statistics therefore
        follow the goals the networks are trained on, not only the goals the actors pursued.
        """
        steps = episode.length
        step = self._rng.integers(0, steps, size=steps)
        episode_index = np.zeros(steps, dtype=np.int64)
        goal = her_future_goals(
            episode.achieved_goal[None], episode.goal[None], episode_index, step, self.relabel_probability, self._rng
        )
        self.observation_normalizer.update(episode.observation[step])
        self.goal_normalizer.update(goal)

    def update(self, batch: TransitionBatch) -> UpdateMetrics:
        """One gradient step of critic and actor on `batch`, then the target update when it is due."""
        return mean_metrics(self.train_step(self.to_device(batch)), 1)

    def to_device(self, batch: TransitionBatch) -> TensorBatch:
        """The batch as tensors on this DDPG's device: shared memory on the CPU, an asynchronous copy to a GPU."""
        _check_float32(batch)
        arrays = (batch.observation, batch.action, batch.reward, batch.next_observation, batch.goal)
        if self.device.type == "cpu":
            return TensorBatch(*(torch.from_numpy(array) for array in arrays))
        # From pinned host memory a non_blocking copy is a DMA transfer queued behind the running gradient steps,
        # so the host goes on sampling instead of waiting for the device.
        return TensorBatch(
            *(torch.from_numpy(array).pin_memory().to(self.device, non_blocking=True) for array in arrays)
        )

    def train_step(self, batch: TensorBatch) -> torch.Tensor:
        """`update` on a batch already on the device; (critic_loss, actor_loss, mean_q) as a device tensor.

        Nothing here waits for the device (no `.item()`): the caller sums the results of many steps and copies
        the sum to the host once (`mean_metrics`).
        """
        observation = self.observation_normalizer.normalize_tensor(batch.observation)
        next_observation = self.observation_normalizer.normalize_tensor(batch.next_observation)
        goal = self.goal_normalizer.normalize_tensor(batch.goal)
        action = batch.action
        reward = batch.reward

        # One autocast region for all forward passes, so each weight is cast to bf16 once per step; the backward
        # passes run outside it, as torch's autocast asks.
        with self.forward_precision():
            with torch.no_grad():
                next_q = self.target_critic(next_observation, goal, self.target_actor(next_observation, goal))
                target_q = torch.clamp_(reward + self.config.gamma * next_q, -self.clip_return, 0.0)
            q = self.critic(observation, goal, action)
            policy_action = self.actor(observation, goal)
            policy_q = self.critic(observation, goal, policy_action)
        critic_loss = torch.mean(torch.square(q - target_q))
        actor_loss = -torch.mean(policy_q) + self.config.action_l2 * torch.mean(
            torch.square(policy_action / MAX_ACTION)
        )

        self.apply_losses(critic_loss, actor_loss)
        return torch.stack((critic_loss.detach(), actor_loss.detach(), q.detach().mean()))

    def apply_losses(self, critic_loss: torch.Tensor, actor_loss: torch.Tensor) -> None:
        """A step's two gradient steps from its losses, the critic's and the actor's, then the target update if due."""
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.actor_optimizer.zero_grad(set_to_none=True)
        # Only the actor's gradients: the critic's weights must not learn from the actor loss, and not computing
        # their weight gradients saves work (the gradient still flows through the critic to the action).
        actor_loss.backward(inputs=self._actor_parameters)
        self.critic_optimizer.step()
        self.actor_optimizer.step()

        self.updates += 1
        if self.updates % self.target_update_interval == 0:
            self.update_target_networks()

    def forward_precision(self) -> contextlib.AbstractContextManager[object]:
        """The context the forward passes of a gradient step run in: a bf16 autocast under bf16, else nothing."""
        if self.precision is Precision.BF16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def update_target_networks(self) -> None:
        """target <- polyak * target + (1 - polyak) * online, for all parameters in one fused call."""
        torch._foreach_lerp_(self._target_parameters, self._online_parameters, 1.0 - self.config.polyak)

    @torch.no_grad()
    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Deterministic actions for raw observations (B, obs_dim) and goals (B, goal_dim), float32."""
        normalized_observation = torch.from_numpy(self.observation_normalizer.normalize(observation)).to(self.device)
        normalized_goal = torch.from_numpy(self.goal_normalizer.normalize(goal)).to(self.device)
        return self.actor(normalized_observation, normalized_goal).cpu().numpy()

    def snapshot(self, version: int, with_critic: bool = False) -> PolicySnapshot:
        """The acting policy; `with_critic` adds the online critic, for strategies that value candidate goals."""
        return PolicySnapshot(
            version=version,
            actor_weights=weights_to_numpy(self.actor),
            critic_weights=weights_to_numpy(self.critic) if with_critic else {},
            observation_stats=self.observation_normalizer.stats(),
            goal_stats=self.goal_normalizer.stats(),
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything to resume, every tensor on the host: a checkpoint loads on any device, GPU or none."""
        state = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "observation_normalizer": self.observation_normalizer.state_dict(),
            "goal_normalizer": self.goal_normalizer.state_dict(),
            "updates": self.updates,
            "rng": self._rng.bit_generator.state,
        }
        return state if self.device.type == "cpu" else _on_host(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load `state_dict` from any device: modules copy into their own device, optimizers move their state."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.target_critic.load_state_dict(state["target_critic"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.observation_normalizer.load_state_dict(state["observation_normalizer"])
        self.goal_normalizer.load_state_dict(state["goal_normalizer"])
        self.updates = int(state["updates"])
        self._rng.bit_generator.state = state["rng"]


def _on_host(value: Any) -> Any:
    """`value` with every tensor in its dicts and lists copied to the CPU (on the CPU already: the same tensor)."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {key: _on_host(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_on_host(item) for item in value)
    return value


def _check_float32(batch: TransitionBatch) -> None:
    for name in ("observation", "action", "reward", "next_observation", "goal"):
        array = getattr(batch, name)
        if array.dtype != np.float32:
            raise TypeError(f"TransitionBatch.{name} is {array.dtype}; DDPG trains on float32 batches only")
