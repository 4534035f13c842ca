"""MEGA's and OMEGA's curriculum side: the achieved-goal density, the Q cutoff of reachable goals, OMEGA's alpha.

MEGA (Pitis et al. 2020, "Maximum Entropy Gain Exploration") pursues, each episode, the achieved goal of lowest
density among candidates the agent can still reach (critic value at or above a cutoff); OMEGA keeps the task's own
goal with probability alpha = 1 / max(beta + KL(p_dg || p_ag), 1), so the agent moves to the task's goals as the
achieved goals come to cover them. The curriculum keeps the achieved goals and the density; it publishes candidates
with their log densities, the cutoff and alpha. The actor values the candidates with its critic and chooses
(`dcrl.core.agent.mega`).

What the authors' code (spitis/mrl) does, and where this module departs from it:

- Density. A Gaussian KDE of bandwidth 0.1 on goals z-scored with the mean and std (+ 1e-4) of the goals it is
  fitted on, refitted at every optimize step on 10,000 goals drawn with replacement from the whole per-transition
  achieved-goal buffer (duplicates included, even while the buffer holds fewer than 10,000). Here: every goal when
  there are at most `max_samples`, otherwise `max_samples` drawn without replacement, so no stored goal is drawn
  twice. The std offset is additive, as mrl's: a dimension that barely varies (the height of a block resting on
  the table) is stretched to about unit spread like every other, which is that baseline's behaviour.
- Log density. sklearn's KernelDensity (mrl's; measured with sklearn 1.9.1) is inaccurate far from the fitted
  goals: on 10,000 standard-normal 3-D goals, queries whose exact log density is below about -20 came out tens to
  hundreds of nats off (up to ~340), so its ordering of the rarest candidates, the very ones MEGA picks between, is
  partly noise (the 10 rarest of 300 queries sat in their exact order at only 6 of 10 places).
  `gaussian_kde_log_density` computes the exact log-sum-exp in numpy. It is also faster: scoring 1000 goals
  against 10,000 took 0.4 s against sklearn's 1.1 s on Fetch-like goals (0.17 s against 0.26 s on standard-normal
  ones), 100 goals 45-50 ms against 100-110 ms, on a loaded 2-core machine. A fit is a mean and a std (about 1 ms
  for 10,000 goals; sklearn builds a kd-tree, 15-20 ms).
- Why DCRL's KDE (`density.py`, M_ag and M_dg) stays sklearn's: the two hardly ever agree to the last bit. On 1000
  standard-normal 3-D goals at bandwidth 0.37, 95% of 20,000 queries differ in the last bits even near the goals (up
  to 1e-12 nats within 5 nats of the peak density); the gap grows to 6e-7 nats at 15-20 nats below the peak, 4e-3 at
  20-30, 13 at 30-60 and 54 beyond. DCRL uses exp(log density) divided by the peak, where that tail is below 1e-13
  and weighs nothing in Eq. 2-6, so sklearn's error does not matter there; but numpy's numbers would change every
  density in its last bits, and with them the exploration goals of every run, which must repeat bit for bit from
  their config and checkpoints. MEGA ranks log densities in the tail itself, so it needs the exact one. (The reason
  for both KDEs is kept here; `density.py` refers to it and docs/algorithm.md, "Two KDEs", sums it up.)
- KL. Every 100 optimize steps mrl draws 1000 desired goals (with replacement), z-scores them with the achieved
  KDE's mean and std, fits a second KDE (same kernel and bandwidth) on them and scores the same 1000 points under
  both: KL = mean log p_dg - mean log p_ag. Both densities live in the same standardized space, so the Jacobian of
  the z-scoring cancels. log p_dg is scored in sample (each point's own kernel included); beta = -3 is calibrated
  on that, so it is kept. alpha is 0 until the first estimate: OMEGA starts as pure MEGA.
- Cutoff. See `CutoffController`.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

_CHUNK_ELEMENTS = 1 << 18  # query rows x samples per block: a 2 MiB float64 block stays in cache


def _goal_matrix(goals: np.ndarray, what: str) -> np.ndarray:
    goals = np.asarray(goals, dtype=np.float64)
    if goals.ndim != 2:
        raise ValueError(f"{what} must have shape (n, goal_dim), got {goals.shape}")
    if not np.isfinite(goals).all():
        raise ValueError(f"{what} hold NaN or inf")
    return goals


def gaussian_kde_log_density(queries: np.ndarray, samples: np.ndarray, bandwidth: float) -> np.ndarray:
    """log of the Gaussian KDE (1/n) sum_i N(q; x_i, h^2 I) at each query, exactly: shape (m,), float64.

    -||q - x||^2 / 2h^2 = (q.x - ||x||^2 / 2) / h^2 - ||q||^2 / 2h^2: the last term is constant along a query's row,
    so it leaves the log-sum-exp over the samples and the rest is one matrix product per block of queries. The
    log-sum-exp subtracts each row's largest term, so a query far from every sample gets its (very negative) log
    density rather than -inf.
    """
    queries = _goal_matrix(queries, "queries")
    samples = _goal_matrix(samples, "samples")
    if len(samples) == 0:
        raise ValueError("a KDE needs at least one sample")
    if queries.shape[1] != samples.shape[1]:
        raise ValueError(f"queries have {queries.shape[1]} dimensions, samples {samples.shape[1]}")
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise ValueError(f"bandwidth must be a finite number > 0, got {bandwidth}")
    n, d = samples.shape
    inverse_variance = 1.0 / (bandwidth * bandwidth)
    weights = np.ascontiguousarray((samples * inverse_variance).T)  # (d, n)
    offsets = -0.5 * inverse_variance * np.einsum("ij,ij->i", samples, samples)  # (n,)
    normalizer = math.log(n) + 0.5 * d * math.log(2.0 * math.pi) + d * math.log(bandwidth)
    out = np.empty(len(queries))
    rows = max(1, _CHUNK_ELEMENTS // n)
    for start in range(0, len(queries), rows):
        block = queries[start : start + rows]
        exponent = block @ weights
        exponent += offsets
        largest = exponent.max(axis=1)
        exponent -= largest[:, None]
        np.exp(exponent, out=exponent)
        query_term = 0.5 * inverse_variance * np.einsum("ij,ij->i", block, block)
        out[start : start + rows] = largest + np.log(exponent.sum(axis=1)) - query_term - normalizer
    return out


def subsample_rows(goals: np.ndarray, n: int, rng: np.random.Generator | None) -> np.ndarray:
    """At most n rows of `goals`: all of them when there are n or fewer, else n drawn uniformly without replacement.

    `rng` may be None only when no draw is needed (len(goals) <= n).
    """
    goals = np.asarray(goals)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if len(goals) <= n:
        return goals
    if rng is None:
        raise ValueError(f"drawing {n} of {len(goals)} goals needs an rng")
    return goals[rng.choice(len(goals), size=n, replace=False)]


class ZScoredKernelDensity:
    """Gaussian KDE of achieved goals z-scored with the mean and std + `std_offset` of the goals it was fitted on.

    `fit` keeps at most `max_samples` goals (see `subsample_rows`); `log_density` is in the standardized space
    (no Jacobian back to goal units), so it compares goals under one fit, not across fits.
    """

    def __init__(self, bandwidth: float = 0.1, max_samples: int = 10_000, std_offset: float = 1e-4) -> None:
        if not (math.isfinite(bandwidth) and bandwidth > 0):
            raise ValueError(f"bandwidth must be a finite number > 0, got {bandwidth}")
        if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
            raise ValueError(f"max_samples must be an integer >= 1, got {max_samples!r}")
        if not (math.isfinite(std_offset) and std_offset > 0):
            raise ValueError(f"std_offset must be a finite number > 0, got {std_offset}")
        self.bandwidth = float(bandwidth)
        self.max_samples = max_samples
        self.std_offset = float(std_offset)
        self._mean: np.ndarray | None = None
        self._std = np.ones(0)
        self._samples = np.zeros((0, 0))

    @property
    def fitted(self) -> bool:
        return self._mean is not None

    @property
    def mean(self) -> np.ndarray:
        return self._fitted_mean().copy()

    @property
    def std(self) -> np.ndarray:
        """The per-dimension scale of the z-scoring: the fitted goals' std plus `std_offset`."""
        self._fitted_mean()
        return self._std.copy()

    @property
    def samples(self) -> np.ndarray:
        """The fitted goals, standardized: the kernel centres."""
        self._fitted_mean()
        return self._samples

    def fit(self, goals: np.ndarray, rng: np.random.Generator | None = None) -> None:
        """Fit on goals (n >= 1, goal_dim), or on `max_samples` of them drawn with `rng` when there are more."""
        goals = np.asarray(goals)
        if goals.ndim != 2 or len(goals) == 0:
            raise ValueError(f"fit needs goals of shape (n >= 1, goal_dim), got {goals.shape}")
        # Draw first: a buffer of a million goals is converted and checked only for the rows kept.
        goals = _goal_matrix(subsample_rows(goals, self.max_samples, rng), "fit goals")
        self._mean = goals.mean(axis=0)
        self._std = goals.std(axis=0) + self.std_offset
        self._samples = (goals - self._mean) / self._std

    def standardize(self, goals: np.ndarray) -> np.ndarray:
        """Goals in the KDE's space: (g - mean) / (std + std_offset) of the fitted goals."""
        mean = self._fitted_mean()
        goals = _goal_matrix(goals, "goals")
        if goals.shape[1] != len(mean):
            raise ValueError(f"goals must have shape (n, {len(mean)}), got {goals.shape}")
        return (goals - mean) / self._std

    def log_density(self, goals: np.ndarray) -> np.ndarray:
        """log p_ag of each goal (n, goal_dim) in the standardized space: shape (n,), float64."""
        return gaussian_kde_log_density(self.standardize(goals), self._samples, self.bandwidth)

    def _fitted_mean(self) -> np.ndarray:
        if self._mean is None:
            raise RuntimeError("ZScoredKernelDensity used before fit: call fit(goals) first")
        return self._mean


def desired_vs_achieved_kl(desired_samples: np.ndarray, kde: ZScoredKernelDensity) -> float:
    """KL(p_dg || p_ag) as mrl estimates it: mean over the desired samples of log p_dg - log p_ag.

    The desired samples (mrl: 1000, drawn by the caller) are z-scored with the achieved KDE's mean and std; p_dg is
    a KDE of the same bandwidth fitted on them and scored at them (in sample), p_ag the achieved KDE.
    """
    standardized = kde.standardize(desired_samples)
    if len(standardized) == 0:
        raise ValueError("the KL estimate needs at least one desired goal")
    log_p_dg = gaussian_kde_log_density(standardized, standardized, kde.bandwidth)
    log_p_ag = gaussian_kde_log_density(standardized, kde.samples, kde.bandwidth)
    return float(log_p_dg.mean() - log_p_ag.mean())


def omega_alpha(beta: float, kl: float) -> float:
    """OMEGA's probability of keeping the task's goal: alpha = 1 / max(beta + KL, 1), in (0, 1].

    alpha is 1 while KL <= 1 - beta (4 for beta = -3) and falls as 1 / (beta + KL) beyond.
    """
    if not (math.isfinite(beta) and math.isfinite(kl)):
        raise ValueError(f"beta and KL must be finite numbers, got beta = {beta}, KL = {kl}")
    return 1.0 / max(beta + kl, 1.0)


def q_cutoff_floor(gamma: float, max_episode_steps: int) -> float:
    """The lowest Q cutoff: minus the discounted return of failing for 80% of an episode, -(1 - r^0.8T) / (1 - r).

    r = min(gamma, 0.99), as mrl computes it. gamma = 0.98, T = 50: -(1 - 0.98^40) / 0.02 = -27.715.
    """
    if not (math.isfinite(gamma) and 0.0 < gamma < 1.0):
        raise ValueError(f"gamma must lie in (0, 1), got {gamma}")
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
    r = min(gamma, 0.99)
    return -(1.0 - r ** (0.8 * max_episode_steps)) / (1.0 - r)


def pursued_goal_reached(achieved_goal: np.ndarray, goal: np.ndarray, distance_threshold: float) -> bool:
    """Intrinsic success as mrl counts it: the pursued goal was reached at some step, not only at the last.

    `achieved_goal` (T + 1, goal_dim) holds the state before each action and the final one; rows 1..T (the states
    after an action) count, within `distance_threshold` strictly as the Fetch envs' is_success. mrl skips the last
    transition; counting it makes an episode's `success` (reached at the end) imply this one.
    """
    achieved_goal = np.asarray(achieved_goal, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    if achieved_goal.ndim != 2 or len(achieved_goal) < 2 or goal.shape != achieved_goal.shape[1:]:
        raise ValueError(
            f"need achieved goals (T + 1 >= 2, goal_dim) and one goal, got {achieved_goal.shape}, {goal.shape}"
        )
    if not (math.isfinite(distance_threshold) and distance_threshold > 0):
        raise ValueError(f"distance_threshold must be a finite number > 0, got {distance_threshold}")
    distance = np.linalg.norm(achieved_goal[1:] - goal, axis=1)
    return bool((distance < distance_threshold).any())


class CutoffController:
    """The Q cutoff below which MEGA takes a candidate goal for out of reach, moved by the intrinsic success rate.

    Rule (mrl's AchievedGoalCuriosity, run once per finished episode): the intrinsic successes (the pursued goal
    reached, `pursued_goal_reached`) of the latest `window` episodes are kept. When the window is full:
      - mean >= `upper` (0.7): the agent reaches its goals, so it may pursue harder ones:
        cutoff = max(lower_bound, cutoff - step), and the window is emptied;
      - mean <= `lower` (0.3): cutoff = max(min(initial, cutoff + step), floor), and the window is emptied;
      - otherwise nothing moves and the window slides on, checked again after the next episode.
    Emptying after a move means each move is judged on `window` fresh episodes: at most one move per `window`
    episodes.

    The bounds. The cutoff never rises above `initial` (-3) and never falls below `floor` (`q_cutoff_floor`, -27.7
    on a 50-step Fetch task with gamma 0.98). A decrease also stops at `lower_bound`, the lowest candidate value
    seen at the checks so far (never below `floor`, never above `initial`): a cutoff below every candidate's value
    rules nothing out, and would take many low-success windows to climb back. It starts at max(initial, floor), so
    a caller that reports no candidate values (`lowest_candidate_q=None`) would pin the cutoff at `initial` under
    mrl's rule; here such a check bounds the decrease by `floor` alone. Report the value always or never.

    Order. mrl checks the window just before it appends the episode that just ended, so its decisions trail by one
    episode, and folds in the values of the candidates it is about to rank; here the episode is appended and then
    checked, with the lowest value among the candidates that episode's goal was chosen from.
    """

    def __init__(
        self,
        *,
        floor: float,
        initial: float = -3.0,
        window: int = 10,
        lower: float = 0.3,
        upper: float = 0.7,
        step: float = 1.0,
    ) -> None:
        if not (math.isfinite(floor) and math.isfinite(initial)):
            raise ValueError(f"floor and initial cutoff must be finite, got floor = {floor}, initial = {initial}")
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an integer >= 1, got {window!r}")
        if not 0.0 <= lower < upper <= 1.0:
            raise ValueError(f"need 0 <= lower < upper <= 1 success thresholds, got lower = {lower}, upper = {upper}")
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"step must be a finite number > 0, got {step}")
        self.floor = float(floor)
        self.initial = float(initial)
        self.window = window
        self.lower = float(lower)
        self.upper = float(upper)
        self.step = float(step)
        self._ceiling = max(self.initial, self.floor)
        self._cutoff = self._ceiling
        self._lower_bound = self._ceiling
        self._successes: deque[bool] = deque(maxlen=window)

    @property
    def cutoff(self) -> float:
        return self._cutoff

    @property
    def lower_bound(self) -> float:
        """How far a decrease may go: max(floor, min(initial, lowest candidate value reported at a check))."""
        return self._lower_bound

    def observe(self, success: bool, lowest_candidate_q: float | None = None) -> None:
        """Take in one finished episode: whether it reached its pursued goal, and optionally the lowest critic value
        among the candidates its goal was chosen from."""
        if lowest_candidate_q is not None and math.isnan(lowest_candidate_q):
            raise ValueError("lowest_candidate_q is NaN")
        self._successes.append(bool(success))
        if len(self._successes) < self.window:
            return
        if lowest_candidate_q is None:
            bound = self.floor
        else:
            self._lower_bound = max(self.floor, min(self._lower_bound, float(lowest_candidate_q)))
            bound = self._lower_bound
        rate = sum(self._successes) / self.window
        if rate >= self.upper:
            # min(): a cutoff already below the bound (checks without a reported value) does not jump up to it.
            self._cutoff = min(self._cutoff, max(bound, self._cutoff - self.step))
            self._successes.clear()
        elif rate <= self.lower:
            self._cutoff = max(min(self.initial, self._cutoff + self.step), self.floor)
            self._successes.clear()

    def state_dict(self) -> dict[str, Any]:
        return {
            "window": self.window,
            "cutoff": self._cutoff,
            "lower_bound": self._lower_bound,
            "successes": list(self._successes),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["window"]) != self.window:
            raise ValueError(
                f"cutoff checkpoint has a success window of {state['window']} episodes; this one {self.window}: "
                "resume with the checkpoint's window"
            )
        successes = [bool(s) for s in state["successes"]]
        if len(successes) > self.window:
            raise ValueError(f"cutoff checkpoint holds {len(successes)} successes; the window holds {self.window}")
        cutoff, lower_bound = float(state["cutoff"]), float(state["lower_bound"])
        if not (self.floor <= lower_bound <= self._ceiling and self.floor <= cutoff <= self._ceiling):
            raise ValueError(
                f"cutoff checkpoint has cutoff {cutoff} and lower bound {lower_bound}; "
                f"allowed: within [{self.floor}, {self._ceiling}]"
            )
        self._cutoff = cutoff
        self._lower_bound = lower_bound
        self._successes = deque(successes, maxlen=self.window)
