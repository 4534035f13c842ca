"""The goal-selection equations of Section IV, one function each, on plain arrays.

Pipeline of one refit: the achieved-goal densities give each buffered achieved goal a sample probability (Eq. 2-4),
B_ag is drawn with it, B_aug is drawn around members of B_ag (Section IV.D), and B_ag u B_aug is ranked by the
desired-goal density (Eq. 5, Ours_D) or by its normalized element-wise entropy (Eq. 6, Ours_E) to keep the top
exploration goals. epsilon (Section IV.C) says how often an actor pursues one of them.
"""

from __future__ import annotations

import math

import numpy as np

from dcrl.core.config import Ranking


def _check_densities(density: np.ndarray) -> np.ndarray:
    density = np.asarray(density, dtype=np.float64)
    if density.ndim != 1 or len(density) == 0:
        raise ValueError(f"densities must be a non-empty 1-D array, got shape {density.shape}")
    if not (np.isfinite(density).all() and (density >= 0).all()):
        raise ValueError("densities must be finite and >= 0")
    return density


def achieved_goal_sample_probability(density: np.ndarray) -> np.ndarray:
    """Eq. 3-4: the sample probability of each achieved goal from its density rho_i = M_ag(ag_i) (Eq. 2).

    rho_hat_i = (rho_i - rho_min) / sum_n (rho_n - rho_min) and p_i = softmax(1 - rho_hat)_i, so rarer goals are
    likelier. Degenerate case: when every density is equal, the sum in Eq. 3 is 0; then every rho_hat is taken as 0
    and p is uniform, which is the limit of Eq. 4 as the densities approach each other.

    The rho_hat sum to 1, so over N goals p_max / p_min <= e, and for N = 1000 the preference for rare goals is
    mild (p stays within about e^(max rho_hat) of uniform): that is Eq. 4 as written.
    """
    density = _check_densities(density)
    shifted = density - density.min()
    largest = shifted.max()
    if largest > 0:
        # Dividing by the largest first leaves rho_hat unchanged and keeps the sum finite for huge densities.
        scaled = shifted / largest
        normalized = scaled / scaled.sum()
    else:
        normalized = np.zeros_like(density)
    logits = 1.0 - normalized
    weights = np.exp(logits - logits.max())
    return weights / weights.sum()


def sample_achieved_goals(goals: np.ndarray, probability: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """B_ag: n achieved goals drawn with replacement with the probabilities of Eq. 4.

    With replacement, as the first author's code draws (np.random.choice(..., replace=True, p=...)): each draw
    follows Eq. 4 exactly, and B_ag (256) can be drawn from a buffer that holds fewer goals early in training.
    """
    goals = np.asarray(goals, dtype=np.float32)
    probability = np.asarray(probability, dtype=np.float64)
    if goals.ndim != 2 or len(goals) == 0 or probability.shape != (len(goals),):
        raise ValueError(f"need goals (N >= 1, goal_dim) and probability (N,), got {goals.shape}, {probability.shape}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    chosen = rng.choice(len(goals), size=n, replace=True, p=probability)
    return goals[chosen]


def augment_goals(selected: np.ndarray, n: int, radius: float, table_top: bool, rng: np.random.Generator) -> np.ndarray:
    """B_aug (Section IV.D): n goals, each a uniformly chosen member g' of B_ag plus an offset inside B_near^g'.

    The offset is uniform in the ball of radius Delta around g' (every augmented goal lies within Delta of its
    source, so it would also have rewarded the transitions that reached g'). On table-top tasks goals lie on the
    table, so the offset is uniform in the horizontal disk and the last coordinate (height) is kept.
    """
    selected = np.asarray(selected, dtype=np.float32)
    if selected.ndim != 2 or len(selected) == 0:
        raise ValueError(f"augment_goals needs selected goals of shape (n >= 1, goal_dim), got {selected.shape}")
    if n < 0 or not (math.isfinite(radius) and radius >= 0):
        raise ValueError(f"need n >= 0 and a finite radius >= 0, got n = {n}, radius = {radius}")
    goal_dim = selected.shape[1]
    ball_dim = goal_dim - 1 if table_top and goal_dim > 1 else goal_dim
    sources = selected[rng.integers(0, len(selected), size=n)]
    # A Gaussian vector has a uniformly distributed direction; radius * U^(1/d) makes the point uniform in the ball.
    direction = rng.standard_normal((n, ball_dim))
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    direction = np.divide(direction, norm, out=np.zeros_like(direction), where=norm > 0)
    distance = radius * rng.random((n, 1)) ** (1.0 / ball_dim)
    offset = np.zeros((n, goal_dim))
    offset[:, :ball_dim] = direction * distance
    return (sources + offset).astype(np.float32)


# Ranking by the desired-goal density (Eq. 5-6).
#
# What p is. The paper writes p(g) = M_dg(g) and e = -p log p. A KDE density is not a probability: it is not
# bounded by 1 and its scale depends on the bandwidth, the dimension and the extent of the data. The first author's
# code computes e = scipy.special.entr(exp(score_samples(z-scored g))) from the raw density, so the shape of the
# ranking depends on that scale: -p log p rises with p up to p = 1/e and falls after, and turns negative above 1.
# Where every density stays below 1/e, entropy ranking orders goals exactly as density ranking does; where
# densities exceed 1, the centre gets the most negative entropy and ranks last. Measured on 1000 desired goals
# z-scored as that code does, bandwidth 0.1: FetchReach 0.06-0.20 and FetchPickAndPlace 0.06-0.45 (so raw entropy
# ranking is nearly density ranking there), FetchPush and FetchSlide 0.2-0.7 (half of them above 1/e).
#
# What we do. p is the desired density relative to its peak, p = M_dg(g) / max M_dg, with the peak taken over the
# desired goals the model was fitted on and p clipped to [0, 1]. Then -p log p is 0 at the centre (p = 1), tends to
# 0 far outside (p -> 0) and is largest where the density has fallen to 1/e of its peak: the edge of the desired
# distribution, which is what the paper says the ranking prefers ("high priority on goals at the boundary of the
# desired distribution, and ignore the ones with extremely low density ... and high density"). It is independent of
# the KDE's scale: multiplying every density and the peak by the same factor leaves the ranking unchanged. It needs
# a bandwidth wide enough to smooth the KDE's noise, or noisy interior goals fall near 1/e too: hence Scott's rule
# by default (curriculum.bandwidth; benchmarks/ranking_bandwidth.py).


def desired_goal_probability(density: np.ndarray, peak_density: float) -> np.ndarray:
    """Eq. 5 as a probability: p(g) = M_dg(g) / peak, clipped to [0, 1] (a goal denser than the peak is central)."""
    density = _check_densities(density)
    if not (math.isfinite(peak_density) and peak_density > 0):
        raise ValueError(f"peak_density must be finite and > 0, got {peak_density}")
    return np.clip(density / peak_density, 0.0, 1.0)


def element_wise_entropy(probability: np.ndarray) -> np.ndarray:
    """Eq. 6 numerator: e = -p log p for p in [0, 1], with 0 log 0 = 0."""
    probability = np.asarray(probability, dtype=np.float64)
    if not ((probability >= 0) & (probability <= 1)).all():
        raise ValueError("element-wise entropy needs probabilities in [0, 1]")
    safe = np.where(probability > 0, probability, 1.0)
    return -probability * np.log(safe)


def normalized_entropy(probability: np.ndarray) -> np.ndarray:
    """Eq. 6: e_hat_i = e_i / sum_j e_j. When every e is 0 (all goals at the centre or far outside) it is uniform."""
    entropy = element_wise_entropy(probability)
    total = entropy.sum()
    if total > 0:
        return entropy / total
    return np.full(len(entropy), 1.0 / len(entropy))


def rank_by_entropy(density: np.ndarray, peak_density: float) -> np.ndarray:
    """Ours_E: indices of the goals by decreasing normalized entropy (Eq. 6) of their desired-goal probability."""
    scores = normalized_entropy(desired_goal_probability(density, peak_density))
    return np.argsort(-scores, kind="stable")


def rank_by_density(density: np.ndarray) -> np.ndarray:
    """Ours_D: indices of the goals by decreasing desired-goal density (Eq. 5)."""
    return np.argsort(-_check_densities(density), kind="stable")


def top_exploration_goals(
    candidates: np.ndarray, desired_density: np.ndarray, k: int, ranking: Ranking, *, peak_density: float
) -> np.ndarray:
    """The k best-ranked candidates (B_ag u B_aug) by `ranking`; all of them, ranked, when there are fewer than k.

    `desired_density` holds M_dg of each candidate and `peak_density` the peak of M_dg (only the entropy ranking
    uses it; see the comment above `desired_goal_probability`).
    """
    candidates = np.asarray(candidates, dtype=np.float32)
    if candidates.ndim != 2 or np.shape(desired_density) != (len(candidates),):
        raise ValueError(
            f"need candidates (n, goal_dim) and one density each, got {candidates.shape}, {np.shape(desired_density)}"
        )
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if len(candidates) == 0:
        return candidates
    match ranking:
        case Ranking.ENTROPY:
            order = rank_by_entropy(desired_density, peak_density)
        case Ranking.DENSITY:
            order = rank_by_density(desired_density)
        case _:
            raise ValueError(f"unknown ranking {ranking!r}; allowed: {', '.join(r.value for r in Ranking)}")
    return candidates[order[:k]]


def explore_ratio(alpha: float, test_success: float) -> float:
    """Section IV.C: epsilon = alpha * exp(-2 p_s), the probability that an actor pursues an exploration goal."""
    if not (math.isfinite(alpha) and 0 <= alpha <= 1):
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    if not (math.isfinite(test_success) and 0 <= test_success <= 1):
        raise ValueError(f"test success must lie in [0, 1], got {test_success}")
    return alpha * math.exp(-2.0 * test_success)
