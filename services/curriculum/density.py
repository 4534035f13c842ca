"""The KDE density models M_ag and M_dg of Section IV: a Gaussian KDE on z-scored goals (scikit-learn's).

MEGA's achieved-goal density is another Gaussian KDE, in numpy (`achieved_density.py`); its module docstring says
why both exist ("Why DCRL's KDE stays sklearn's").
"""

from __future__ import annotations

import math

import numpy as np
from sklearn.neighbors import KernelDensity

from dcrl.core.config import BandwidthRule


def rule_of_thumb_bandwidth(rule: BandwidthRule, n: int, d: int) -> float:
    """The bandwidth of a rule of thumb for n goals in d dimensions of unit spread (z-scored goals).

    Scott: n^(-1/(d+4)); Silverman: (n (d+2) / 4)^(-1/(d+4)), as scipy.stats.gaussian_kde defines them. For 1000
    goals both give about 0.32 in 2 dimensions and 0.36-0.37 in 3.
    """
    if n < 1 or d < 1:
        raise ValueError(f"a rule of thumb needs n >= 1 goals and d >= 1 dimensions, got n = {n}, d = {d}")
    match BandwidthRule(rule):
        case BandwidthRule.SCOTT:
            return float(n ** (-1.0 / (d + 4)))
        case BandwidthRule.SILVERMAN:
            return float((n * (d + 2) / 4.0) ** (-1.0 / (d + 4)))
    raise ValueError(f"unknown bandwidth rule {rule!r}; allowed: {', '.join(r.value for r in BandwidthRule)}")


class GoalDensityModel:
    """Gaussian kernel density of goals, in the space of goals z-scored with the mean and std of the fitted goals.

    Z-scoring makes one bandwidth fit every task whatever the extent of its goal space. A dimension whose spread is
    below `min_std` is scaled by `min_std` instead of its own std: a constant dimension (z of every desired goal on
    a table-top task) would otherwise divide by zero, and a nearly constant one would magnify differences that mean
    nothing for the task. `density` values live in the standardized space (no Jacobian back to goal units), so
    they compare goals with each other under one fit, not across fits.

    `bandwidth` is a number (fixed, in standardized units) or a rule of thumb (`BandwidthRule`), resolved at each
    fit from the number of goals n and the number d of dimensions that have a spread of their own (std above
    `min_std`; a dimension floored at `min_std` is not a dimension the goals spread over, such as the table height).
    `fitted_bandwidth` holds the value of the last fit.
    """

    def __init__(self, bandwidth: float | BandwidthRule, min_std: float = 1e-6) -> None:
        if isinstance(bandwidth, str):
            try:
                bandwidth = BandwidthRule(bandwidth)
            except ValueError:
                allowed = ", ".join(r.value for r in BandwidthRule)
                raise ValueError(f"bandwidth must be a number > 0 or one of {allowed}; got {bandwidth!r}") from None
        elif not (math.isfinite(bandwidth) and bandwidth > 0):
            raise ValueError(f"bandwidth must be a finite number > 0, got {bandwidth}")
        if not min_std > 0:
            raise ValueError(f"min_std must be > 0, got {min_std}")
        self.bandwidth = bandwidth
        self.fitted_bandwidth = math.nan
        self.min_std = min_std
        self._kde: KernelDensity | None = None
        self._mean = np.zeros(0)
        self._std = np.ones(0)
        self._peak_density = 0.0

    @property
    def fitted(self) -> bool:
        return self._kde is not None

    @property
    def peak_density(self) -> float:
        """The highest density among the fitted goals: the density at the centre of the distribution."""
        self._fitted_kde()
        return self._peak_density

    def fit(self, goals: np.ndarray) -> None:
        """Fit to goals of shape (n, goal_dim), n >= 1; a later fit replaces the earlier one."""
        goals = np.asarray(goals, dtype=np.float64)
        if goals.ndim != 2 or len(goals) == 0:
            raise ValueError(f"fit needs goals of shape (n >= 1, goal_dim), got {goals.shape}")
        if not np.isfinite(goals).all():
            raise ValueError("fit goals hold NaN or inf")
        self._mean = goals.mean(axis=0)
        spread = goals.std(axis=0)
        self._std = np.maximum(spread, self.min_std)
        if isinstance(self.bandwidth, BandwidthRule):
            spread_dims = max(1, int((spread > self.min_std).sum()))
            self.fitted_bandwidth = rule_of_thumb_bandwidth(self.bandwidth, len(goals), spread_dims)
        else:
            self.fitted_bandwidth = float(self.bandwidth)
        self._kde = KernelDensity(kernel="gaussian", bandwidth=self.fitted_bandwidth).fit(self._standardize(goals))
        self._peak_density = float(self.density(goals).max())

    def density(self, goals: np.ndarray) -> np.ndarray:
        """The KDE density of each goal (shape (n, goal_dim)) in the standardized space: shape (n,), float64."""
        kde = self._fitted_kde()
        goals = np.asarray(goals, dtype=np.float64)
        if goals.ndim != 2 or goals.shape[1] != len(self._mean):
            raise ValueError(f"goals must have shape (n, {len(self._mean)}), got {goals.shape}")
        if len(goals) == 0:
            return np.zeros(0)
        return np.exp(kde.score_samples(self._standardize(goals)))

    def standardize(self, goals: np.ndarray) -> np.ndarray:
        """Goals in the space the KDE lives in: z-scored with the fitted goals' mean and (floored) std."""
        self._fitted_kde()
        return (np.asarray(goals, dtype=np.float64) - self._mean) / self._std

    def _standardize(self, goals: np.ndarray) -> np.ndarray:
        return (goals - self._mean) / self._std

    def _fitted_kde(self) -> KernelDensity:
        if self._kde is None:
            raise RuntimeError("GoalDensityModel used before fit: call fit(goals) first")
        return self._kde
