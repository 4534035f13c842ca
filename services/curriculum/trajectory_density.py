"""MEP's trajectory density model (Zhao et al. 2019), curriculum side: fit a mixture to whole achieved-goal paths.

MEP replays an episode more often the rarer its whole achieved-goal trajectory is. The rarity comes from a
variational Bayesian Gaussian mixture fitted to the trajectories flattened into one vector each (T + 1 rows of the
goal, 51 x 3 = 153 numbers on the Fetch tasks), as the authors' code does: sklearn's BayesianGaussianMixture with a
Dirichlet-distribution weight prior, 3 components, full covariances (sklearn's default, which that code keeps).

In dcrl the curriculum fits the model off the learner's critical path, on its own `TrajectoryBuffer` of recent
trajectories, and publishes the mixture (`dcrl.core.trajectories.GaussianMixtureParameters`, on the wire a
`TrajectoryDensity`); the learner scores its replay episodes with them in numpy
(`dcrl.services.learner.priorities.mixture_log_density`) and samples episodes by rank.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import digamma
from sklearn.mixture import BayesianGaussianMixture
from threadpoolctl import threadpool_limits

from dcrl.core.ring_buffer import RingBuffer
from dcrl.core.trajectories import GaussianMixtureParameters

from .buffers import extend_finite

# The curriculum's default window of trajectories. MEP refits once per epoch on the whole replay buffer; the paper
# regime's epoch is 1,600 episodes, so 2,000 recent trajectories cover a little more than one epoch, which is the
# behaviour a once-per-epoch refit describes. The fit cost grows faster than linearly in the number of
# trajectories for 153-dimensional full covariances (several seconds at 2,000, minutes at 10,000), and the
# curriculum shares its cores with the actors and the learner, so the window is not the whole replay buffer.
DEFAULT_TRAJECTORY_CAPACITY = 2000


def _variational_log_offsets(model: BayesianGaussianMixture, dim: int) -> np.ndarray:
    """Per component, the terms sklearn's BayesianGaussianMixture.score_samples adds to log N(x; mean, precision).

    Computed from the fitted public attributes (weight_concentration_, degrees_of_freedom_, mean_precision_) for
    the Dirichlet-distribution weight prior; tests check the result against score_samples.
    """
    concentration = np.asarray(model.weight_concentration_, dtype=np.float64)
    expected_log_weight = digamma(concentration) - digamma(concentration.sum())
    dof = np.asarray(model.degrees_of_freedom_, dtype=np.float64)
    mean_precision = np.asarray(model.mean_precision_, dtype=np.float64)
    log_lambda = dim * math.log(2.0) + digamma(0.5 * (dof[np.newaxis, :] - np.arange(dim)[:, np.newaxis])).sum(0)
    return expected_log_weight - 0.5 * dim * np.log(dof) + 0.5 * (log_lambda - dim / mean_precision)


def fit_trajectory_mixture(
    features: np.ndarray, n_components: int = 3, *, seed: int, blas_threads: int | None = 1
) -> GaussianMixtureParameters:
    """Fit MEP's density model to trajectory features (N, D) and return its parameters.

    BayesianGaussianMixture(weight_concentration_prior_type="dirichlet_distribution", n_components=3,
    covariance_type="full") as the authors' code, other settings sklearn's defaults (k-means initialization, 100
    EM iterations at most, reg_covar 1e-6), plus random_state=seed, which the authors' code leaves unset. sklearn
    warns (ConvergenceWarning) when 100 iterations do not converge; the parameters are usable either way, as in
    the authors' code. The features are fitted in float64 (achieved goals arrive as float32).

    `blas_threads` caps the BLAS threads of the fit (None: leave the process's setting). One by default: the fit is
    a chain of (N, 153) x (153, 153) products too small to gain from threads, and on cores shared with the actors
    and the learner OpenBLAS's spinning threads made a 2,000-trajectory fit 10-15 times slower (about 100-160 s
    instead of 7-12 s for 96 EM iterations on 2 busy cores).
    """
    features = np.asarray(features, dtype=np.float64)
    if n_components < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components}")
    if features.ndim != 2 or features.shape[1] < 1:
        raise ValueError(f"trajectory features must have shape (trajectories, dim), got {features.shape}")
    if blas_threads is not None and blas_threads < 1:
        raise ValueError(f"blas_threads must be >= 1 or None, got {blas_threads}")
    needed = max(2, n_components)
    if len(features) < needed:
        raise ValueError(
            f"a {n_components}-component mixture needs at least {needed} trajectories, got {len(features)}"
        )
    if not np.isfinite(features).all():
        raise ValueError("trajectory features hold NaN or inf")
    model = BayesianGaussianMixture(
        n_components=n_components,
        covariance_type="full",
        weight_concentration_prior_type="dirichlet_distribution",
        random_state=seed,
    )
    with threadpool_limits(limits=blas_threads, user_api="blas"):
        model.fit(features)
    return mixture_parameters(model)


def mixture_parameters(model: BayesianGaussianMixture) -> GaussianMixtureParameters:
    """The parameters of a fitted full-covariance, Dirichlet-distribution BayesianGaussianMixture."""
    if model.covariance_type != "full" or model.weight_concentration_prior_type != "dirichlet_distribution":
        raise ValueError(
            "mixture_parameters reads full-covariance mixtures with a dirichlet_distribution weight prior, got "
            f"covariance_type={model.covariance_type!r}, "
            f"weight_concentration_prior_type={model.weight_concentration_prior_type!r}"
        )
    if not hasattr(model, "means_"):
        raise ValueError("mixture_parameters needs a fitted mixture")
    means = np.asarray(model.means_, dtype=np.float64)
    return GaussianMixtureParameters(
        weights=model.weights_,
        log_offsets=_variational_log_offsets(model, means.shape[1]),
        means=means,
        # sklearn's factor of a full precision is the transpose of a lower-triangular inverse, so its strict lower
        # part is exactly zero; triu makes the layout check independent of that detail.
        precisions_cholesky=np.triu(model.precisions_cholesky_),
    )


class TrajectoryBuffer:
    """The curriculum's FIFO ring of the `capacity` most recent achieved-goal trajectories, float32.

    FIFO, as the curriculum's goal buffers: the density model should describe the agent's recent behaviour, so the
    oldest trajectory is the one to forget.
    """

    def __init__(self, capacity: int, trajectory_length: int, goal_dim: int) -> None:
        """`trajectory_length` is T + 1, the rows of one episode's `achieved_goal`."""
        if capacity < 1 or trajectory_length < 1 or goal_dim < 1:
            raise ValueError(
                "TrajectoryBuffer needs capacity, trajectory_length (T + 1) and goal_dim >= 1, got "
                f"{capacity}, {trajectory_length} and {goal_dim}"
            )
        self.capacity = capacity
        self.trajectory_length = trajectory_length
        self.goal_dim = goal_dim
        self._ring = RingBuffer(capacity, (trajectory_length, goal_dim), np.float32)

    def __len__(self) -> int:
        return len(self._ring)

    def add(self, achieved_goal: np.ndarray) -> None:
        """Append one episode's achieved goals, shape (T + 1, goal_dim)."""
        achieved_goal = np.asarray(achieved_goal, dtype=np.float32)
        expected = (self.trajectory_length, self.goal_dim)
        if achieved_goal.shape != expected:
            raise ValueError(f"a trajectory must have shape {expected} (T + 1, goal_dim), got {achieved_goal.shape}")
        extend_finite(self._ring, achieved_goal[np.newaxis], "trajectory holds NaN or inf")

    def trajectories(self) -> np.ndarray:
        """A copy of the stored trajectories, oldest first: (len(self), T + 1, goal_dim) float32."""
        return self._ring.oldest_first()

    def features(self) -> np.ndarray:
        """`trajectory_features` of the stored trajectories, oldest first: (len(self), (T + 1) * goal_dim)."""
        return self.trajectories().reshape(len(self), self.trajectory_length * self.goal_dim)

    def state_dict(self) -> dict[str, Any]:
        """The ring's slots as they lie (a numpy array, `achieved_goal`) and its position (`next`, `size`)."""
        return self._ring.state_dict("achieved_goal")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._ring.load_state_dict(state, "achieved_goal", "trajectory buffer", "capacity and task")
