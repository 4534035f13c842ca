"""MEGA's and OMEGA's actor side: the goal an episode pursues, from the curriculum's candidates and the critic.

At an episode's start the actor values each candidate achieved goal g with its critic, Q(s0, g, pi(s0, g)), and
pursues the rarest one it can still reach (`choose_mega_goal`); OMEGA first keeps the task's own goal with
probability alpha while that goal is reachable too (`choose_omega_goal`). The curriculum side (the density, the
cutoff, alpha) is `services.curriculum.achieved_density`. numpy only: an actor imports no density library.

How the authors' code (spitis/mrl, DensityAchievedGoalCuriosity) chooses, and what is kept:

- Score. mrl scores each candidate by -softmax(-log p(g)) over the candidates and takes the argmin, after giving
  every candidate with Q < cutoff the score -1e-8 Q (> 0, above every reachable candidate's score in [-1, 0], and
  lowest for the highest Q). softmax is increasing in each logit, so the argmin is the reachable candidate of lowest
  log density: that is what is computed here, directly. The two differ only where mrl's exp underflows: the softmax
  runs over all candidates, unreachable ones included, so reachable candidates more than ~745 nats denser than
  the rarest one score exactly 0 and tie, and the first drawn wins rather than the rarest. Exact ties go to the
  first candidate, as with np.argmin. When no candidate is reachable, the one of highest Q is pursued, as in mrl.
- OMEGA. mrl replaces the task's goal when rand > alpha or Q(s0, g_desired) < cutoff (both evaluated, rand drawn
  every episode), so the task's goal is kept with probability alpha when its value is at the cutoff or above and
  never below it. Its `keep_dg_percent` (-0.1 by default: never), `dg_score_multiplier` (1: no effect) and goal
  overshooting (off) do nothing in the MEGA runs and are left out.

mrl's extras, not adopted. mrl trains MEGA with its own relabelling mix ('rfaab_1_4_3_1_1': 10% real goals, 40%
future, 30% random desired goals, 10% random achieved goals, 10% random behaviour goals) and "go explore" (after
reaching its goal an episode acts at random with probability 0.1 + 0.1 x steps at the goal). Both change what is
learned from every episode whatever goal it pursued. Every strategy in this framework learns with the same DDPG
+ HER future relabelling (k = 4) and the same action noise, so a comparison of strategies measures the goal
selection alone; adopting mrl's extras for MEGA would mix a different learner into that comparison. Results of
this MEGA are therefore those of its goal selection on our learner, not a reproduction of mrl's full agent.
"""

from __future__ import annotations

import math

import numpy as np


def _check_finite_number(value: float, what: str) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value}")
    return value


def choose_mega_goal(candidates: np.ndarray, log_density: np.ndarray, q_values: np.ndarray, cutoff: float) -> int:
    """The index of the candidate to pursue: the lowest log density among those with Q >= cutoff, or, when none
    has, the highest Q. Ties go to the first such candidate.

    `candidates` (N >= 1, goal_dim), `log_density` (N,) (-inf allowed: a density of 0), `q_values` (N,) finite.
    """
    candidates = np.asarray(candidates)
    log_density = np.asarray(log_density, dtype=np.float64)
    q_values = np.asarray(q_values, dtype=np.float64)
    if candidates.ndim != 2 or len(candidates) == 0:
        raise ValueError(f"candidates must have shape (N >= 1, goal_dim), got {candidates.shape}")
    n = len(candidates)
    if log_density.shape != (n,) or q_values.shape != (n,):
        raise ValueError(
            f"need one log density and one Q per candidate ({n}), got {log_density.shape}, {q_values.shape}"
        )
    if np.isnan(log_density).any() or (log_density == np.inf).any():
        raise ValueError("log densities must be finite or -inf")
    if not np.isfinite(q_values).all():
        raise ValueError("Q values hold NaN or inf")
    cutoff = _check_finite_number(cutoff, "cutoff")
    reachable = q_values >= cutoff
    if not reachable.any():
        return int(np.argmax(q_values))
    return int(np.argmin(np.where(reachable, log_density, np.inf)))


def choose_omega_goal(
    desired_goal: np.ndarray,
    q_desired: float,
    mega_goal: np.ndarray,
    alpha: float,
    cutoff: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, bool]:
    """OMEGA: (goal, explored). The task's `desired_goal` is kept (explored False) when a uniform draw u in [0, 1)
    has u <= alpha and Q(s0, desired) >= cutoff; otherwise `mega_goal` is pursued (explored True).

    One draw per call whatever the outcome, so the rng's stream does not depend on the critic's values.
    """
    if not 0.0 <= alpha <= 1.0:  # also refuses NaN
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    q_desired = _check_finite_number(q_desired, "Q of the desired goal")
    cutoff = _check_finite_number(cutoff, "cutoff")
    desired_goal = np.asarray(desired_goal)
    mega_goal = np.asarray(mega_goal)
    if desired_goal.ndim != 1 or mega_goal.shape != desired_goal.shape:
        raise ValueError(f"need two goals of one shape (goal_dim,), got {desired_goal.shape}, {mega_goal.shape}")
    explore = bool(rng.random() > alpha) or q_desired < cutoff
    return (mega_goal if explore else desired_goal), explore
