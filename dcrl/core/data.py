"""The data that moves between actors, learner and curriculum, whether in one process or over Zenoh."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_EPISODE_ARRAYS = ("observation", "achieved_goal", "action", "goal", "desired_goal")


@dataclass(frozen=True)
class Episode:
    """One whole episode of T steps.

    Arrays are float32. `observation` and `achieved_goal` hold T + 1 rows: the state before each action and the
    final state, so transition t goes from row t to row t + 1.
    """

    observation: np.ndarray  # (T + 1, observation_dim)
    achieved_goal: np.ndarray  # (T + 1, goal_dim)
    action: np.ndarray  # (T, action_dim), each in [-1, 1]
    goal: np.ndarray  # (goal_dim,): the goal the policy pursued (an exploration goal or the task's own)
    desired_goal: np.ndarray  # (goal_dim,): the task's original desired goal, for the desired-goal buffer
    success: bool  # the final achieved goal is within delta of the pursued goal
    exploration: bool  # the task's goal was replaced by an exploration goal
    policy_version: int  # version of the weights that acted
    actor_id: int = 0
    sequence: int = 0  # this actor's episode number (1, 2, ...): how the learner's credits tell a lost episode
    policy_incarnation: int = 0  # the learner incarnation whose weights acted (see PolicySnapshot.incarnation)

    @property
    def length(self) -> int:
        return int(self.action.shape[0])

    def __post_init__(self) -> None:
        """Refuse what is no episode of any task: arrays that are not float32, hold NaN or infinity, or disagree on
        T (rows of action, observation and achieved goal) or on the goal's width (achieved, pursued and desired).

        Whether the dimensions are the task's is for the edge to check, where an episode arrives from elsewhere
        (`dcrl.protocol.decode_episode`); an episode built in this process comes from an env of the run's task.
        """
        for name in _EPISODE_ARRAYS:
            array = getattr(self, name)
            if not isinstance(array, np.ndarray) or array.dtype != np.float32:
                found = array.dtype if isinstance(array, np.ndarray) else type(array).__name__
                raise ValueError(f"episode.{name} must be a float32 numpy array, got {found}")
        if self.action.ndim != 2:
            raise ValueError(f"episode.action has shape {self.action.shape}; an episode needs (steps, action_dim)")
        steps = self.length
        if steps < 1:
            raise ValueError(f"episode.action has {steps} rows (steps); an episode has at least 1")
        for name in ("observation", "achieved_goal"):
            array = getattr(self, name)
            if array.ndim != 2 or array.shape[0] != steps + 1:
                raise ValueError(
                    f"episode.{name} has shape {array.shape}; an episode of {steps} steps needs {steps + 1} rows "
                    "(the state before each action and the final one)"
                )
        goal_dim = self.achieved_goal.shape[1]
        for name in ("goal", "desired_goal"):
            array = getattr(self, name)
            if array.shape != (goal_dim,):
                raise ValueError(
                    f"episode.{name} has shape {array.shape}; its achieved goals have {goal_dim} coordinates, so "
                    f"it needs ({goal_dim},)"
                )
        for name in _EPISODE_ARRAYS:
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"episode.{name} holds NaN or infinity; allowed: finite values")


@dataclass(frozen=True)
class NormalizerStats:
    """A running normalizer's state as the policy uses it: x -> clip((clip(x, +-clip_raw) - mean) / std, +-clip)."""

    mean: np.ndarray  # (dim,) float32
    std: np.ndarray  # (dim,) float32, already floored at the normalizer's eps

    def __post_init__(self) -> None:
        """Refuse statistics no normalizer has: other than two finite 1-D float32 arrays of one shape, std > 0.

        Whether `dim` is the task's is for the edge to check (`dcrl.protocol.decode_policy`): statistics built in
        this process come from the learner's own normalizers.
        """
        for name in ("mean", "std"):
            array = getattr(self, name)
            if not isinstance(array, np.ndarray) or array.dtype != np.float32 or array.ndim != 1:
                found = f"{array.dtype} {array.shape}" if isinstance(array, np.ndarray) else type(array).__name__
                raise ValueError(f"normalizer {name} must be a 1-D float32 numpy array, got {found}")
            if not np.isfinite(array).all():
                raise ValueError(f"normalizer {name} holds NaN or infinity; allowed: finite values")
        if self.mean.shape != self.std.shape:
            raise ValueError(
                f"normalizer mean has shape {self.mean.shape} but std {self.std.shape}; allowed: one shape"
            )
        if not (self.std > 0).all():
            raise ValueError(
                f"normalizer std has values <= 0 (min {float(self.std.min())}); allowed: > 0 (floored at eps)"
            )


@dataclass(frozen=True)
class PolicySnapshot:
    """Everything an actor needs to act as the learner's current policy.

    The normalizer statistics are part of the policy: the same weights with other statistics are another policy.
    """

    version: int  # increases by one with every broadcast
    actor_weights: dict[str, np.ndarray]  # torch state_dict of the actor network, as float32 arrays
    observation_stats: NormalizerStats
    goal_stats: NormalizerStats
    incarnation: int = 0
    """Which start of the learner broadcast it (milliseconds since the Unix epoch at that start): a restarted learner
    counts versions from its checkpoint, or from 1 without one, so (incarnation, version) is what increases."""
    critic_weights: dict[str, np.ndarray] = field(default_factory=dict)
    """The critic's state_dict as float32 arrays for strategies that value candidate goals where they are chosen
    (MEGA and OMEGA at the actors, HGG at the curriculum); empty for the others, whose receivers never need it."""

    @property
    def order(self) -> tuple[int, int]:
        """Newer snapshots compare greater: a restarted learner's first snapshot supersedes the old one's last."""
        return (self.incarnation, self.version)


@dataclass(frozen=True)
class DensityGoals:
    """DCRL's payload (Section IV): exploration goals for the actors, augmentation goals for the learner."""

    exploration_goals: np.ndarray  # (K, goal_dim) float32: top-ranked goals of B_ag u B_aug; K = 0 before a fit
    augmentation_goals: np.ndarray  # (M, goal_dim) float32: B_ag u B_aug, for transition augmentation


@dataclass(frozen=True)
class GoalCandidates:
    """MEGA's and OMEGA's payload: achieved goals with their density, for the actor to rank by rarity and value.

    The actor draws its candidates for an episode from `goals`, keeps those its critic values at `cutoff` or more at
    the episode's first state, and pursues the rarest; OMEGA first keeps the task's own goal with probability
    `desired_goal_weight` (its alpha) when that goal's value is above the cutoff too.
    """

    goals: np.ndarray  # (N, goal_dim) float32: achieved goals drawn from the curriculum's buffer; N = 0 before a fit
    log_density: np.ndarray  # (N,) float32: log p_ag of each under the achieved-goal density model
    cutoff: float  # the Q value below which a candidate counts as out of reach
    desired_goal_weight: float  # OMEGA's alpha = 1 / max(beta + KL(p_dg || p_ag), 1); 0 for MEGA


@dataclass(frozen=True)
class MatchedTasks:
    """HGG's payload: tasks (object start, desired goal) matched to hindsight goals of past trajectories.

    An actor plays task j by placing the object at `object_starts[j]` with `desired_goals[j]` as the task's goal,
    and pursues `goals[j]` (plus the goal noise) instead.
    """

    object_starts: np.ndarray  # (J, goal_dim) float32: the object's initial position of each task; J = 0 before one
    desired_goals: np.ndarray  # (J, goal_dim) float32: each task's own desired goal
    goals: np.ndarray  # (J, goal_dim) float32: the hindsight goal matched to each task


@dataclass(frozen=True)
class TrajectoryDensity:
    """MEP's payload: a Gaussian mixture over flattened achieved-goal trajectories, for the learner's priorities.

    log p(x) = logsumexp_k [log_offsets_k + log N(x; means_k, (L_k L_k^T)^-1)], L_k = precisions_cholesky_k, which
    is scikit-learn's BayesianGaussianMixture.score_samples (its log offsets are not log weights: they hold the
    variational expectations of the weights and precisions). Empty arrays (K = 0) before the first fit: the learner
    then samples episodes uniformly.
    """

    weights: np.ndarray  # (K,) float32, sum 1: the posterior mean mixing weights (for logs)
    log_offsets: np.ndarray  # (K,) float32: each component's additive log term of the variational score
    means: np.ndarray  # (K, D) float32, D = (T + 1) * goal_dim
    precisions_cholesky: np.ndarray  # (K, D, D) float32: upper Cholesky factors of the precision matrices


CurriculumPayload = DensityGoals | GoalCandidates | MatchedTasks | TrajectoryDensity | None
"""What a strategy adds to the curriculum message: one closed set of types, each with its own wire form."""


@dataclass(frozen=True)
class CurriculumState:
    """What the curriculum publishes: the strategy's payload for actors and learner, with the success it saw.

    `epsilon` is the probability that an actor pursues a goal other than the task's own: alpha exp(-2 p_s) for
    DCRL, 0 for HER, CHER and MEP, 1 for MEGA and HGG, 1 - alpha for OMEGA (reported; the payload decides).
    """

    version: int  # increases with every refit
    epsilon: float
    test_success: float  # the p_s of the latest test results
    payload: CurriculumPayload = None


@dataclass(frozen=True)
class TestResult:
    """Test success of the deterministic policy on the task's own goals after an epoch."""

    env_steps: int  # training env steps when the evaluation started
    success_rate: float  # in [0, 1]
    episodes: int
    policy_version: int
