"""HGG (Ren et al. 2019, Hindsight Goal Generation): rollout goals chosen by a minimum-cost matching.

Once per cycle of J upcoming tasks (initial achieved goal a_j, desired goal g*_j), HGG picks for each task one goal
from a pool of P recent achieved-goal trajectories. Trajectory i, started from observation s0_i, visited achieved
goals ag_{i,0..T}; pairing it with task j costs

    w(i, j) = min_t [ ||ag_{i,t} - g*_j|| - clip(V_{i,t}, -1/(1-gamma), 0) (1-gamma) D / L ] + c ||ag_{i,0} - a_j||

with V_{i,t} = Q(s0_i, ag_{i,t}, pi(s0_i, ag_{i,t})) the critic's value of going from trajectory i's own initial
observation to its own achieved goal at step t, D the largest ||ag_0 - g*|| seen over many resets, and L the
Lipschitz constant of the paper (5) and c the weight of the initial-state distance (3). The candidate goal of the
pair is ag_{i, t*} at the minimizing step t*; the J pairs of least total cost, each task with a distinct trajectory,
give the J rollout goals, and each rollout pursues its goal plus N(0, 0.05) noise on x and y (Fetch).

So a goal is preferred when it is close to the task's goal (first term), when the agent can already reach it from
where it was reached before (the value term: a low value adds up to D / L), and when the trajectory started where
the task starts (last term). As the value grows, the chosen goals move from what the agent has achieved towards
the desired goals.

What this module follows of the authors' code, and where it differs:

- Value scaling. The paper writes the penalty as V / L. The code divides V by L / D / (1 - gamma), i.e. it
  rescales the clipped value from [-1/(1-gamma), 0] to [-D, 0] before dividing by L, so the penalty is at most
  D / L whatever gamma is. That is the formula above, with the same sign (V <= 0, so the penalty is >= 0).
- Distance. Euclidean everywhere. The authors' FetchPush-with-obstacle variant measures the initial-state term,
  the movement filter and D with a hand-made obstacle-aware distance while the goal term stays Euclidean; that
  distance encodes one particular obstacle layout and is not part of this module.
- Matching. The code solves a min-cost max-flow (source -> trajectories -> tasks -> sink, unit capacities) in C
  with costs truncated to integer millionths; `match_goals` solves the same problem exactly in floating point with
  `scipy.optimize.linear_sum_assignment` (see its docstring for why the two agree).
- Pool padding. Until the pool holds `capacity` trajectories, the code tiles it cyclically up to `capacity` before
  matching, so a trajectory can serve several tasks (up to capacity // n + 1 of them). `padding_copies` gives those
  multiplicities and `match_goals(copies=...)` reproduces that assignment exactly without building the tiled pool.
  With an empty pool the code pursues the desired goals themselves (still with the x, y noise on Fetch).

Two defaults of the authors' code change the experiment, and we do NOT adopt them: their replay buffer is Energy-
Based Prioritization (Zhao and Tresp 2018; `buffer_type="energy"`) rather than uniform HER replay, and their Fetch
tasks default to modified goal distributions (`goal="interval"`: the object starts on one segment of the table
and the goal lies on a far segment) rather than the standard tasks. Every strategy here learns with the same
DDPG + HER replay on the paper's task distributions, unmodified, so a comparison between strategies isolates goal
generation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from dcrl.core.checkpoint import array_to_tensor
from dcrl.core.ring_buffer import RingBuffer

# Elements of each (chunk, T+1, J) array built per chunk of trajectories in `hgg_cost_matrix`: 2**21 float64 are
# 16 MiB, so P = 1000, T+1 = 51, J = 50 takes 2 chunks, at most about 50 MiB at once whatever P is.
_CHUNK_ELEMENTS = 1 << 21


def _as_array(value: Any, dtype: type[np.generic]) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=dtype)


class TrajectoryPool:
    """The last `capacity` achieved-goal trajectories (T+1, G) whose object moved, each with its initial observation.

    The initial observation s0_i is kept because the value term of the cost is Q(s0_i, ag_{i,t}): the critic's
    value of reaching trajectory i's achieved goals from where trajectory i started.

    A trajectory enters only if ||ag_T - ag_0|| > min_movement, first against last achieved goal as in the
    authors' code (an episode that pushed the object away and back is left out; on FetchReach the achieved goal
    is the gripper, so there it is the gripper that must move). Trajectories that leave the object where it was
    would make every candidate goal the object's start. FIFO: once full, each new trajectory replaces the oldest.
    The trajectory length and dimensions are fixed by the first insert.
    """

    def __init__(self, capacity: int = 1000, min_movement: float = 0.01) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"TrajectoryPool needs an integer capacity >= 1, got {capacity!r}")
        if not (math.isfinite(min_movement) and min_movement >= 0):
            raise ValueError(f"min_movement must be finite and >= 0, got {min_movement}")
        self.capacity = capacity
        self.min_movement = float(min_movement)
        # Two rings written together, so always at the same position; made at the first insert, which fixes the shapes.
        self._achieved: RingBuffer | None = None  # rows (T+1, G)
        self._initial: RingBuffer | None = None  # rows (obs_dim,)

    def __len__(self) -> int:
        return 0 if self._achieved is None else len(self._achieved)

    def insert(self, achieved_goal: np.ndarray, initial_observation: np.ndarray) -> bool:
        """Keep the trajectory if its object moved more than `min_movement`; return whether it was kept."""
        achieved_goal = np.asarray(achieved_goal, dtype=np.float32)
        initial_observation = np.asarray(initial_observation, dtype=np.float32)
        if achieved_goal.ndim != 2 or len(achieved_goal) < 1 or initial_observation.ndim != 1:
            raise ValueError(
                "insert needs achieved_goal of shape (T+1, goal_dim) and initial_observation of shape (obs_dim,), "
                f"got {achieved_goal.shape} and {initial_observation.shape}"
            )
        if not (np.isfinite(achieved_goal).all() and np.isfinite(initial_observation).all()):
            raise ValueError("trajectory holds NaN or inf")
        if self._achieved is None or self._initial is None:
            self._allocate(achieved_goal.shape, initial_observation.shape[0])
        assert self._achieved is not None and self._initial is not None
        if achieved_goal.shape != self._achieved.row_shape or initial_observation.shape != self._initial.row_shape:
            raise ValueError(
                f"this pool holds trajectories of shape {self._achieved.row_shape} with observations of shape "
                f"{self._initial.row_shape}, got {achieved_goal.shape} and {initial_observation.shape}"
            )
        movement = float(np.linalg.norm(achieved_goal[-1].astype(np.float64) - achieved_goal[0]))
        if not movement > self.min_movement:
            return False
        self._achieved.append(achieved_goal)
        self._initial.append(initial_observation)
        return True

    def add_episode(self, episode: Any) -> bool:
        """`insert` of a finished episode (`dcrl.core.data.Episode`): its achieved goals and its first observation."""
        return self.insert(episode.achieved_goal, episode.observation[0])

    def trajectories(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the kept trajectories, oldest first: achieved (n, T+1, G) and initial observations (n, obs_dim).

        Empty arrays of shape (0, 0, 0) and (0, 0) before the first insert.
        """
        if self._achieved is None or self._initial is None:
            return np.zeros((0, 0, 0), dtype=np.float32), np.zeros((0, 0), dtype=np.float32)
        return self._achieved.oldest_first(), self._initial.oldest_first()

    def copies(self) -> np.ndarray:
        """How many tasks each kept trajectory (oldest first) may serve under the authors' padding of the pool."""
        return padding_copies(len(self), self.capacity)

    def state_dict(self) -> dict[str, Any]:
        """The kept trajectories oldest first, as tensors (what `dcrl.core.checkpoint` saves), and the settings."""
        achieved, initial = self.trajectories()
        return {
            "capacity": self.capacity,
            "min_movement": self.min_movement,
            "achieved_goal": array_to_tensor(achieved),
            "initial_observation": array_to_tensor(initial),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from `state_dict` (tensors or numpy arrays); the pool must have the checkpoint's capacity."""
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"trajectory pool checkpoint has capacity {int(state['capacity'])}; this pool has {self.capacity}: "
                "build it with the checkpoint's pool size"
            )
        achieved = _as_array(state["achieved_goal"], np.float32)
        initial = _as_array(state["initial_observation"], np.float32)
        if achieved.ndim != 3 or initial.ndim != 2 or len(achieved) != len(initial) or len(achieved) > self.capacity:
            raise ValueError(
                f"trajectory pool checkpoint holds achieved goals {achieved.shape} and observations {initial.shape}; "
                f"need (n, T+1, G) and (n, obs_dim) with the same n <= {self.capacity}"
            )
        self.min_movement = float(state["min_movement"])
        self._achieved = self._initial = None
        if len(achieved) == 0:
            return
        self._allocate(achieved.shape[1:], initial.shape[1])
        assert self._achieved is not None and self._initial is not None
        self._achieved.load_oldest_first(achieved)
        self._initial.load_oldest_first(initial)

    def _allocate(self, trajectory_shape: tuple[int, ...], observation_dim: int) -> None:
        self._achieved = RingBuffer(self.capacity, trajectory_shape, np.float32)
        self._initial = RingBuffer(self.capacity, (observation_dim,), np.float32)


def padding_copies(size: int, capacity: int) -> np.ndarray:
    """The authors' pool padding as multiplicities: trajectory k (oldest first) of `size` may serve this many tasks.

    Until the pool is full, their code repeats its trajectories cyclically up to `capacity` entries before
    matching, so trajectory k appears capacity // size times, plus once more for the capacity % size oldest ones.
    A full pool gives every trajectory one copy. An empty pool gives none (then the desired goals are pursued).
    """
    if size < 0 or capacity < 1 or size > capacity:
        raise ValueError(f"need 0 <= size <= capacity and capacity >= 1, got size {size}, capacity {capacity}")
    if size == 0:
        return np.zeros(0, dtype=np.int64)
    copies = np.full(size, capacity // size, dtype=np.int64)
    copies[: capacity % size] += 1
    return copies


def trajectory_values(
    value: Callable[[np.ndarray, np.ndarray], np.ndarray], achieved: np.ndarray, initial_observation: np.ndarray
) -> np.ndarray:
    """V_{i,t} = value(s0_i, ag_{i,t}) for every pool trajectory and step: shape (P, T+1), unclipped.

    `value(observations (N, obs_dim), goals (N, G)) -> (N,)` is the actor's Q(o, g, pi(o, g)), called once on all
    P (T+1) pairs (51,000 for a full pool of Fetch episodes). The observation is the trajectory's own initial
    observation for every step, as in the authors' code: Fetch observations hold no goal, so the pair is the state
    the trajectory started from with the goal replaced by one of its later achieved goals.
    """
    achieved = np.asarray(achieved, dtype=np.float32)
    initial_observation = np.asarray(initial_observation, dtype=np.float32)
    if achieved.ndim != 3 or initial_observation.ndim != 2 or len(achieved) != len(initial_observation):
        raise ValueError(
            f"need achieved (P, T+1, G) and initial_observation (P, obs_dim), got {achieved.shape}, "
            f"{initial_observation.shape}"
        )
    P, steps, goal_dim = achieved.shape
    observations = np.repeat(initial_observation, steps, axis=0)
    values = np.asarray(value(observations, achieved.reshape(P * steps, goal_dim)), dtype=np.float64)
    if values.shape != (P * steps,):
        raise ValueError(f"value returned shape {values.shape}; expected ({P * steps},), one value per pair")
    return values.reshape(P, steps)


# --- The cost of pairing a trajectory with a task ---------------------------------------------------------------


def hgg_cost_matrix(
    achieved: np.ndarray,
    values: np.ndarray,
    task_starts: np.ndarray,
    task_goals: np.ndarray,
    gamma: float,
    max_distance: float,
    c: float = 3.0,
    L: float = 5.0,
) -> tuple[np.ndarray, np.ndarray]:
    """w(i, j) of the module docstring for P trajectories and J tasks: (cost (P, J) float64, best_step (P, J) int).

    achieved (P, T+1, G): the pool's achieved goals. values (P, T+1): V_{i,t}, clipped here to [-1/(1-gamma), 0]
    (the range of a return of rewards in {-1, 0}). task_starts (J, G): a_j, each task's initial achieved goal.
    task_goals (J, G): g*_j. best_step[i, j] is the t that minimizes the bracket, so the candidate goal of the pair
    is achieved[i, best_step[i, j]]; on ties the first such t (np.argmin, as the authors' code).

    Same formula and sign as the authors' code: the value term is V (1-gamma) D / L with V <= 0, subtracted, so a
    goal the critic cannot reach costs up to D / L more; it differs from the paper's V / L by that rescaling.
    Computed in chunks of trajectories so each (chunk, T+1, J) array stays within 16 MiB.
    """
    achieved = np.asarray(achieved, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    task_starts = np.asarray(task_starts, dtype=np.float64)
    task_goals = np.asarray(task_goals, dtype=np.float64)
    if achieved.ndim != 3 or achieved.shape[1] < 1:
        raise ValueError(f"achieved must have shape (P, T+1 >= 1, G), got {achieved.shape}")
    P, steps, goal_dim = achieved.shape
    if values.shape != (P, steps):
        raise ValueError(f"values must have shape {(P, steps)} (one per achieved goal), got {values.shape}")
    if task_goals.ndim != 2 or task_goals.shape[1] != goal_dim or task_starts.shape != task_goals.shape:
        raise ValueError(
            f"task_starts and task_goals must both have shape (J, {goal_dim}), got {task_starts.shape}, "
            f"{task_goals.shape}"
        )
    for name, array in (("achieved", achieved), ("values", values), ("tasks", task_goals), ("starts", task_starts)):
        if not np.isfinite(array).all():
            raise ValueError(f"{name} hold NaN or inf")
    if not (math.isfinite(gamma) and 0 <= gamma < 1):
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    if not (math.isfinite(max_distance) and max_distance > 0):
        raise ValueError(f"max_distance must be finite and > 0, got {max_distance}")
    if not (math.isfinite(c) and c >= 0) or not (math.isfinite(L) and L > 0):
        raise ValueError(f"need a finite c >= 0 and a finite L > 0, got c = {c}, L = {L}")

    J = len(task_goals)
    cost = np.empty((P, J), dtype=np.float64)
    best_step = np.empty((P, J), dtype=np.int64)
    if P == 0 or J == 0:
        return cost, best_step
    clipped = np.clip(values, -1.0 / (1.0 - gamma), 0.0)
    penalty = -clipped * ((1.0 - gamma) * max_distance / L)  # (P, T+1), in [0, D / L]
    start_term = c * np.linalg.norm(achieved[:, 0, None, :] - task_starts[None, :, :], axis=-1)  # (P, J)
    chunk = max(1, _CHUNK_ELEMENTS // (steps * J))
    for begin in range(0, P, chunk):
        end = min(begin + chunk, P)
        # (chunk, T+1, J): distance from every achieved goal to every task goal, plus the step's value penalty.
        # Summed one coordinate at a time: 2-3 times faster than np.linalg.norm over a short last axis.
        bracket = np.zeros((end - begin, steps, J))
        for k in range(goal_dim):
            difference = achieved[begin:end, :, k, None] - task_goals[None, None, :, k]
            bracket += difference * difference
        np.sqrt(bracket, out=bracket)
        bracket += penalty[begin:end, :, None]
        steps_at = bracket.argmin(axis=1)  # (chunk, J)
        best_step[begin:end] = steps_at
        cost[begin:end] = np.take_along_axis(bracket, steps_at[:, None, :], axis=1)[:, 0, :]
    cost += start_term
    return cost, best_step


# --- The matching -----------------------------------------------------------------------------------------------


def match_goals(
    cost: np.ndarray,
    best_step: np.ndarray,
    achieved: np.ndarray,
    *,
    copies: np.ndarray | None = None,
    fallback_goals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The rollout goal of each task by a min-cost assignment: (goals (J, G) float32, matched_trajectory (J,) int).

    Task j gets trajectory i = matched_trajectory[j] and goal achieved[i, best_step[i, j]]; the assignment
    minimizes the total cost over all ways of giving each task a distinct trajectory (or, with `copies`, of letting
    trajectory i serve at most copies[i] tasks: `padding_copies` reproduces the authors' padded pool).

    Why this is the authors' min-cost max-flow. Their network has source -> trajectory i (capacity 1, cost 0),
    trajectory i -> task j (capacity 1, cost w(i, j)) and task j -> sink (capacity 1, cost 0). With integer
    capacities min-cost flow has an optimal integral solution (the constraint matrix is totally unimodular, and
    successive shortest paths only ever push whole units), so an optimal flow uses each trajectory at most once and
    each task at most once: it is a matching, and its cost is the sum of the w on its edges. The maximum flow is
    min(P, J) = J when P >= J, so the max-flow matchings are exactly those that give every task a distinct
    trajectory, and the cheapest of them is the rectangular assignment problem that `linear_sum_assignment`
    solves exactly. Repeating trajectory i's row copies[i] times is the same as giving its source edge capacity
    copies[i]. The two can pick different matchings only on ties (or, in their code, on costs that differ by less
    than the 1e-6 to which it truncates them); the total cost is the same.

    Fewer trajectory slots than tasks (sum of copies < J, e.g. an empty or nearly empty pool with one copy each):
    every slot is still used, by the tasks that make the total cost least, and the remaining tasks pursue their
    own `fallback_goals` (the desired goals, which is what the authors' code pursues with an empty pool) with
    matched_trajectory -1. Without `fallback_goals` that case is a ValueError.
    """
    cost = np.asarray(cost, dtype=np.float64)
    best_step = np.asarray(best_step)
    achieved = np.asarray(achieved, dtype=np.float32)
    if cost.ndim != 2 or best_step.shape != cost.shape:
        raise ValueError(f"need cost and best_step of the same shape (P, J), got {cost.shape} and {best_step.shape}")
    P, J = cost.shape
    if achieved.ndim != 3 or len(achieved) != P:
        raise ValueError(
            f"achieved must have shape ({P}, T+1, G), one trajectory per row of cost, got {achieved.shape}"
        )
    if not np.isfinite(cost).all():
        raise ValueError("cost holds NaN or inf")
    if P and ((best_step < 0) | (best_step >= achieved.shape[1])).any():
        raise ValueError(f"best_step must index a step of the trajectories, 0 to {achieved.shape[1] - 1}")
    if copies is None:
        copies = np.ones(P, dtype=np.int64)
    copies = np.asarray(copies)
    if copies.shape != (P,) or (copies < 0).any():
        raise ValueError(f"copies must hold one integer >= 0 per trajectory, shape ({P},), got {copies.shape}")
    # An empty pool's trajectories() are (0, 0, 0): then the goal dimension comes from the fallback goals.
    goal_dim = achieved.shape[2]
    if fallback_goals is not None:
        fallback_goals = np.asarray(fallback_goals, dtype=np.float32)
        if fallback_goals.ndim != 2 or len(fallback_goals) != J or (P and fallback_goals.shape[1] != goal_dim):
            raise ValueError(
                f"fallback_goals must have shape ({J}, {goal_dim if P else 'G'}), got {fallback_goals.shape}"
            )
        goal_dim = fallback_goals.shape[1]

    # More than J copies of one trajectory can never all be used: capping keeps the matrix at most (P J, J).
    rows = np.repeat(np.arange(P), np.minimum(copies, J).astype(np.int64))
    if len(rows) < J and fallback_goals is None:
        raise ValueError(
            f"{len(rows)} trajectory slots for {J} tasks: pass fallback_goals (the tasks' desired goals) for the "
            "tasks no trajectory can serve, or match fewer tasks"
        )
    goals = np.empty((J, goal_dim), dtype=np.float32)
    matched = np.full(J, -1, dtype=np.int64)
    if fallback_goals is not None:
        goals[:] = fallback_goals
    if len(rows) and J:
        slot, task = linear_sum_assignment(cost[rows])
        trajectory = rows[slot]
        matched[task] = trajectory
        goals[task] = achieved[trajectory, best_step[trajectory, task]]
    return goals, matched


# --- D and the goal noise ---------------------------------------------------------------------------------------


def max_goal_distance(initial_achieved: np.ndarray, desired: np.ndarray) -> float:
    """D = max_r ||ag_0^r - g*^r|| over R resets of the task (the authors draw R = 1000 once, at the start).

    The caller resets an environment R times and feeds the initial achieved goals and desired goals here.
    """
    initial_achieved = np.asarray(initial_achieved, dtype=np.float64)
    desired = np.asarray(desired, dtype=np.float64)
    if initial_achieved.ndim != 2 or len(initial_achieved) == 0 or desired.shape != initial_achieved.shape:
        raise ValueError(
            f"need initial_achieved and desired of the same shape (R >= 1, G), got {initial_achieved.shape} and "
            f"{desired.shape}"
        )
    if not (np.isfinite(initial_achieved).all() and np.isfinite(desired).all()):
        raise ValueError("goals hold NaN or inf")
    distance = float(np.linalg.norm(initial_achieved - desired, axis=1).max())
    if distance <= 0:
        raise ValueError("every reset's desired goal equals its initial achieved goal: D would be 0")
    return distance


def perturb_goals(
    goals: np.ndarray, sigma: float, rng: np.random.Generator, dims: Sequence[int] = (0, 1)
) -> np.ndarray:
    """A float32 copy of goals ((G,) or (N, G)) with independent N(0, sigma) noise added to coordinates `dims`.

    The authors add N(0, delta) with delta the task's distance threshold (0.05 on Fetch) to x and y of every
    matched goal of a Fetch task, and no noise on other tasks (there: sigma 0 or dims ()). Not clipped, as theirs:
    a noisy goal may fall a little outside the table; the noise is about one success radius.
    """
    goals = np.array(goals, dtype=np.float32, copy=True)
    if goals.ndim not in (1, 2) or goals.shape[-1] == 0:
        raise ValueError(f"goals must have shape (G,) or (N, G) with G >= 1, got {goals.shape}")
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be finite and >= 0, got {sigma}")
    goal_dim = goals.shape[-1]
    index = np.asarray(dims, dtype=np.int64).reshape(-1)
    if len(set(index.tolist())) != len(index) or ((index < 0) | (index >= goal_dim)).any():
        raise ValueError(f"dims must be distinct coordinates in 0 to {goal_dim - 1}, got {tuple(dims)}")
    if len(index) == 0 or sigma == 0:
        return goals
    noise = rng.normal(0.0, sigma, size=(*goals.shape[:-1], len(index)))
    goals[..., index] += noise.astype(np.float32)
    return goals
