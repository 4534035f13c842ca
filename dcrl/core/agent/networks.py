"""Goal-conditioned actor and critic (UVFA): MLPs on normalized (observation, goal), as in openai/baselines HER."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

MAX_ACTION = 1.0
"""Actions are in [-1, 1] for every Fetch task: the actor's tanh output is scaled by this."""


class MLP(nn.Sequential):
    """Linear-ReLU hidden layers and a linear output layer that always computes in fp32.

    Under a bf16 autocast (`ddpg.precision`) the hidden layers' products, nearly all the work, run in bf16, while the
    output layer takes their features as fp32 with autocast off: a Q value near -50 in bf16 would be rounded to a
    step of 0.25, coarser than the TD errors the critic learns from. Without autocast this is plain nn.Sequential.
    """

    def __init__(self, input_dim: int, output_dim: int, hidden_size: int, hidden_layers: int) -> None:
        layers: list[nn.Module] = []
        width = input_dim
        for _ in range(hidden_layers):
            layers += [nn.Linear(width, hidden_size), nn.ReLU()]
            width = hidden_size
        layers.append(nn.Linear(width, output_dim))
        super().__init__(*layers)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        *hidden, output = self
        features = inputs
        for layer in hidden:
            features = layer(features)
        device_type = features.device.type
        if torch.is_autocast_enabled(device_type):
            with torch.autocast(device_type, enabled=False):
                return output(features.float())
        return output(features)


def init_weights(module: nn.Module, generator: torch.Generator) -> None:
    """Glorot-uniform weights and zero biases (baselines' TF dense-layer default), from an explicit generator.

    An explicit generator keeps initialization reproducible without touching torch's global random state.
    """
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight, generator=generator)
            nn.init.zeros_(layer.bias)


class GoalConditioned(nn.Module):
    """An MLP on normalized observation and goal for actions bounded by `max_action`: the actor and the critic, each
    saying what its MLP takes and gives (`mlp_sizes`)."""

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        hidden_size: int = 256,
        hidden_layers: int = 3,
        max_action: float = 1.0,
    ) -> None:
        super().__init__()
        self.max_action = max_action
        self.net = MLP(*self.mlp_sizes(observation_dim, goal_dim, action_dim), hidden_size, hidden_layers)

    @staticmethod
    def mlp_sizes(observation_dim: int, goal_dim: int, action_dim: int) -> tuple[int, int]:
        """The MLP's input and output sizes."""
        raise NotImplementedError


class Actor(GoalConditioned):
    """pi(s, g) = max_action * tanh(MLP([s, g])), on normalized observation and goal."""

    @staticmethod
    def mlp_sizes(observation_dim: int, goal_dim: int, action_dim: int) -> tuple[int, int]:
        return observation_dim + goal_dim, action_dim

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(torch.cat((observation, goal), dim=-1)))


class Critic(GoalConditioned):
    """Q(s, g, a) = MLP([s, g, a / max_action]), on normalized observation and goal."""

    @staticmethod
    def mlp_sizes(observation_dim: int, goal_dim: int, action_dim: int) -> tuple[int, int]:
        return observation_dim + goal_dim + action_dim, 1

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q values of shape (B,)."""
        inputs = torch.cat((observation, goal, action / self.max_action), dim=-1)
        return self.net(inputs).squeeze(-1)


def weight_shapes(network: nn.Module) -> dict[str, tuple[int, ...]]:
    """Names and shapes of a network's weights: what a policy message must carry for it, exactly."""
    return {name: tuple(tensor.shape) for name, tensor in network.state_dict().items()}


def weights_to_numpy(network: nn.Module) -> dict[str, np.ndarray]:
    """A network's state_dict as float32 numpy copies on the host, for a `PolicySnapshot` (safe to send or keep).

    This is the only place a learner on a GPU copies weights to the host: once per broadcast, not per update.
    """
    return {
        name: tensor.detach().to("cpu", torch.float32).numpy().copy() for name, tensor in network.state_dict().items()
    }


def load_weights(network: nn.Module, weights: dict[str, np.ndarray]) -> None:
    """Load float32 numpy weights from `weights_to_numpy` into a network of the same shape.

    torch's strict load is the one check of names and shapes here (a decoded policy message was checked against
    the receiving network's template at the edge already); its refusal gets the hint of what to change.
    """
    try:
        network.load_state_dict(
            {name: torch.from_numpy(np.asarray(array, dtype=np.float32)) for name, array in weights.items()}
        )
    except RuntimeError as error:
        raise ValueError(
            f"{type(network).__name__.lower()} weights do not fit this network ({' '.join(str(error).split())}); "
            "build it for the learner's task with its hidden_size and hidden_layers"
        ) from None
