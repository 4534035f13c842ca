"""Whole achieved-goal trajectories as vectors, and a Gaussian mixture over them: what MEP's curriculum fits and its
learner scores with (services/curriculum/trajectory_density.py, services/learner/priorities.py), kept here so that
neither service imports the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


def trajectory_features(achieved_goal: np.ndarray) -> np.ndarray:
    """(E, T + 1, G) achieved-goal trajectories -> (E, (T + 1) * G) vectors, row-major (step 0's goal first).

    Not normalized, as in the authors' code: the achieved goals of one task already share units (metres), and
    the density is only compared across trajectories of one fit.
    """
    achieved_goal = np.asarray(achieved_goal)
    if achieved_goal.ndim != 3 or 0 in achieved_goal.shape:
        raise ValueError(
            f"trajectory_features needs achieved goals of shape (episodes, T + 1, goal_dim), got {achieved_goal.shape}"
        )
    episodes, rows, goal_dim = achieved_goal.shape
    return achieved_goal.reshape(episodes, rows * goal_dim)


def _frozen_float64(name: str, value: Any, ndim: int) -> np.ndarray:
    array = np.array(value, dtype=np.float64, copy=True)
    if array.ndim != ndim:
        raise ValueError(f"GaussianMixtureParameters.{name} must be {ndim}-D, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"GaussianMixtureParameters.{name} holds NaN or inf")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class GaussianMixtureParameters:
    """What the learner needs to evaluate the fitted mixture's `score_samples`, as read-only float64 arrays.

    log p(x) = logsumexp_k [ log_offsets_k + log N(x; means_k, (L_k L_k^T)^-1) ], with L_k = precisions_cholesky_k
    (upper triangular, positive diagonal, as sklearn stores it for full covariances).

    `log_offsets` is not log(weights). sklearn's variational mixture scores a sample with the expected log weight
    E[log pi_k] = digamma(alpha_k) - digamma(sum alpha) plus Wishart and mean-precision terms,
    -D/2 log nu_k + (D log 2 + sum_i digamma((nu_k - i) / 2) - D / beta_k) / 2, per component; with D = 153 those
    terms move components by tens of nats relative to each other, so the plug-in mixture with `weights` would rank
    trajectories differently from the authors' code. `weights` (the posterior mean mixing weights, summing to 1)
    travel along for logs only.

    Held as float64, in which the learner evaluates the log densities. On the wire (`TrajectoryDensity`) the
    curriculum sends the fit rounded to float32 (3 x 153 x 153 factors are about 0.28 MB, once per refit), so the
    learner scores with the float32-rounded mixture, not with sklearn's to 1e-6: the fitted precisions of nearly
    constant dimensions (a block that never moved) reach 1e6. Only the order of the log densities reaches the
    replay (`rank_priorities` turns ranks into priorities).
    """

    weights: np.ndarray  # (K,)
    log_offsets: np.ndarray  # (K,)
    means: np.ndarray  # (K, D)
    precisions_cholesky: np.ndarray  # (K, D, D)

    def __post_init__(self) -> None:
        weights = _frozen_float64("weights", self.weights, 1)
        log_offsets = _frozen_float64("log_offsets", self.log_offsets, 1)
        means = _frozen_float64("means", self.means, 2)
        chol = _frozen_float64("precisions_cholesky", self.precisions_cholesky, 3)
        k, d = means.shape
        if k < 1 or d < 1:
            raise ValueError(f"GaussianMixtureParameters needs at least one component and dimension, got {means.shape}")
        if weights.shape != (k,) or log_offsets.shape != (k,) or chol.shape != (k, d, d):
            raise ValueError(
                f"GaussianMixtureParameters with means {means.shape} needs weights and log_offsets ({k},) and "
                f"precisions_cholesky ({k}, {d}, {d}); got {weights.shape}, {log_offsets.shape}, {chol.shape}"
            )
        if (weights < 0).any() or not math.isclose(float(weights.sum()), 1.0, rel_tol=1e-6):
            raise ValueError(f"GaussianMixtureParameters.weights must be >= 0 and sum to 1, got {weights}")
        # The log-determinant is the sum of the log diagonal only for a triangular factor with a positive diagonal.
        if (np.tril(chol, k=-1) != 0).any():
            raise ValueError(
                "GaussianMixtureParameters.precisions_cholesky must be upper triangular (sklearn's layout)"
            )
        if not (np.diagonal(chol, axis1=1, axis2=2) > 0).all():
            raise ValueError("GaussianMixtureParameters.precisions_cholesky must have a positive diagonal")
        for name, array in (("weights", weights), ("log_offsets", log_offsets), ("means", means)):
            object.__setattr__(self, name, array)
        object.__setattr__(self, "precisions_cholesky", chol)

    @property
    def n_components(self) -> int:
        return int(self.means.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def state_dict(self) -> dict[str, np.ndarray]:
        """The four arrays (copies, writable), for a checkpoint or a message."""
        return {
            "weights": self.weights.copy(),
            "log_offsets": self.log_offsets.copy(),
            "means": self.means.copy(),
            "precisions_cholesky": self.precisions_cholesky.copy(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> GaussianMixtureParameters:
        return cls(
            weights=state["weights"],
            log_offsets=state["log_offsets"],
            means=state["means"],
            precisions_cholesky=state["precisions_cholesky"],
        )
