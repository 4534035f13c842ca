"""MEGA and OMEGA: the achieved-goal KDE, the Q cutoff, OMEGA's alpha and KL, and the actor's goal choice."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp
from scipy.stats import multivariate_normal
from sklearn.neighbors import KernelDensity

from dcrl.core.agent.mega import choose_mega_goal, choose_omega_goal
from dcrl.services.curriculum.achieved_density import (
    CutoffController,
    ZScoredKernelDensity,
    desired_vs_achieved_kl,
    gaussian_kde_log_density,
    omega_alpha,
    pursued_goal_reached,
    q_cutoff_floor,
    subsample_rows,
)

FETCH_FLOOR = -27.714979802452465  # -(1 - 0.98^40) / 0.02: gamma 0.98, 50 steps


def reference_log_density(queries: np.ndarray, samples: np.ndarray, bandwidth: float) -> np.ndarray:
    """log (1/n) sum_i N(q; x_i, h^2 I), one query at a time, with scipy's normal density."""
    d = samples.shape[1]
    out = []
    for q in np.atleast_2d(queries):
        terms = [multivariate_normal.logpdf(q, mean=x, cov=bandwidth**2 * np.eye(d)) for x in samples]
        out.append(logsumexp(terms) - math.log(len(samples)))
    return np.array(out)


def mrl_choice(log_density: np.ndarray, q_values: np.ndarray, cutoff: float) -> int:
    """mrl's scoring written plainly: score = -softmax(-log p) over all candidates, unreachable ones get -1e-8 Q,
    and the lowest score wins."""
    logits = -log_density
    weights = np.exp(logits - logits.max())
    score = -weights / weights.sum()
    bad = q_values < cutoff
    score[bad] = q_values[bad] * -1e-8
    return int(np.argmin(score))


# --- the KDE ------------------------------------------------------------------------------------------------------


def test_log_density_of_one_kernel_is_the_normal_log_density_by_hand():
    # One sample at 0, h = 0.5, query 1: log N(1; 0, 0.25) = -0.5 log(2 pi 0.25) - 1 / (2 * 0.25) = -2.22579...
    value = gaussian_kde_log_density(np.array([[1.0]]), np.array([[0.0]]), 0.5)
    assert value[0] == pytest.approx(-2.2257913526447273, abs=1e-12)


def test_log_density_on_three_points_matches_scipy():
    samples = np.array([[0.0, 0.0, 0.0], [0.1, -0.05, 0.2], [-0.3, 0.2, 0.05]])
    queries = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.1], [1.0, 1.0, 1.0]])
    np.testing.assert_allclose(
        gaussian_kde_log_density(queries, samples, 0.1), reference_log_density(queries, samples, 0.1), rtol=1e-10
    )


def test_log_density_stays_exact_far_from_every_sample_and_across_blocks():
    rng = np.random.default_rng(3)
    samples = rng.standard_normal((5000, 3))  # 5000 samples: 52 queries per block, so 120 queries take 3 blocks
    queries = rng.standard_normal((120, 3)) * rng.uniform(0.5, 6.0, size=(120, 1))
    ours = gaussian_kde_log_density(queries, samples, 0.1)
    exact = np.array([logsumexp(-((q - samples) ** 2).sum(axis=1) / 0.02) for q in queries]) - (
        math.log(5000) + 1.5 * math.log(2 * math.pi) + 3 * math.log(0.1)
    )
    assert np.isfinite(ours).all() and ours.min() < -1000  # some queries are far outside the samples
    np.testing.assert_allclose(ours, exact, rtol=1e-10, atol=1e-8)


def test_log_density_matches_sklearn_where_sklearn_is_accurate():
    # sklearn's KernelDensity is mrl's; near the samples (log p > -15) the two agree.
    rng = np.random.default_rng(4)
    samples = rng.standard_normal((300, 3))
    queries = samples[:50] + 0.05 * rng.standard_normal((50, 3))
    ours = gaussian_kde_log_density(queries, samples, 0.1)
    theirs = KernelDensity(kernel="gaussian", bandwidth=0.1).fit(samples).score_samples(queries)
    assert (ours > -15).all()
    np.testing.assert_allclose(ours, theirs, rtol=1e-8)


def test_zscored_kde_standardizes_with_the_population_std_plus_the_offset():
    goals = np.array([[0.0, 5.0, 0.0], [1.0, 5.0, 2.0], [2.0, 5.0, 4.0]])
    kde = ZScoredKernelDensity(bandwidth=0.1)
    kde.fit(goals)
    spread = math.sqrt(2.0 / 3.0)  # population std of 0, 1, 2
    np.testing.assert_allclose(kde.mean, [1.0, 5.0, 2.0])
    np.testing.assert_allclose(kde.std, [spread + 1e-4, 1e-4, 2 * spread + 1e-4])
    queries = np.array([[1.0, 5.0, 2.0], [0.5, 5.0, 1.0], [3.0, 5.0, 0.0]])
    z = lambda g: (g - [1.0, 5.0, 2.0]) / [spread + 1e-4, 1e-4, 2 * spread + 1e-4]  # noqa: E731
    np.testing.assert_allclose(kde.log_density(queries), reference_log_density(z(queries), z(goals), 0.1), rtol=1e-10)


def test_zscored_kde_fits_on_at_most_max_samples_distinct_goals():
    goals = np.arange(30, dtype=np.float64).reshape(10, 3)
    kde = ZScoredKernelDensity(max_samples=4)
    with pytest.raises(ValueError, match="needs an rng"):
        kde.fit(goals)
    kde.fit(goals, np.random.default_rng(0))
    fitted = kde.samples * kde.std + kde.mean
    assert len(fitted) == 4 and len(np.unique(fitted.round(6), axis=0)) == 4
    assert all(any(np.allclose(row, goal) for goal in goals) for row in fitted)
    # No more than max_samples: every goal, no rng needed.
    kde.fit(goals[:4])
    np.testing.assert_allclose(kde.samples * kde.std + kde.mean, goals[:4])


def test_subsample_rows_refuses_a_bad_count_and_kde_refuses_use_before_fit():
    with pytest.raises(ValueError, match="integer >= 1"):
        subsample_rows(np.zeros((3, 2)), 0, None)
    with pytest.raises(RuntimeError, match="before fit"):
        ZScoredKernelDensity().log_density(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="bandwidth"):
        ZScoredKernelDensity(bandwidth=0.0)


# --- OMEGA's KL and alpha -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kl", "alpha"), [(0.0, 1.0), (3.0, 1.0), (4.5, 1.0 / 1.5), (10.0, 1.0 / 7.0)])
def test_omega_alpha_is_one_over_max_of_beta_plus_kl_and_one(kl, alpha):
    assert omega_alpha(-3.0, kl) == pytest.approx(alpha, abs=1e-15)


def test_omega_alpha_refuses_non_finite_inputs():
    with pytest.raises(ValueError, match="finite"):
        omega_alpha(-3.0, math.nan)


def test_kl_is_zero_when_the_desired_goals_are_the_fitted_achieved_goals():
    goals = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.3, 2.0, 1.0]])
    kde = ZScoredKernelDensity()
    kde.fit(goals)
    assert desired_vs_achieved_kl(goals, kde) == pytest.approx(0.0, abs=1e-12)


def test_kl_matches_a_reference_in_the_achieved_space():
    rng = np.random.default_rng(5)
    achieved = rng.normal(0.0, 1.0, size=(40, 3))
    desired = rng.normal(2.0, 0.5, size=(15, 3))
    kde = ZScoredKernelDensity(bandwidth=0.3)
    kde.fit(achieved)
    z_achieved = (achieved - achieved.mean(axis=0)) / (achieved.std(axis=0) + 1e-4)
    z_desired = (desired - achieved.mean(axis=0)) / (achieved.std(axis=0) + 1e-4)
    expected = (
        reference_log_density(z_desired, z_desired, 0.3).mean()
        - reference_log_density(z_desired, z_achieved, 0.3).mean()
    )
    kl = desired_vs_achieved_kl(desired, kde)
    assert kl == pytest.approx(expected, rel=1e-10)
    assert kl > 4  # desired goals outside the achieved ones: alpha = 1 / (KL - 3) < 1
    assert omega_alpha(-3.0, kl) < 1.0


# --- the cutoff ---------------------------------------------------------------------------------------------------


def test_cutoff_floor_is_the_return_of_failing_for_80_percent_of_the_episode():
    assert q_cutoff_floor(0.98, 50) == pytest.approx(FETCH_FLOOR, abs=1e-12)
    assert q_cutoff_floor(0.995, 100) == pytest.approx(-(1 - 0.99**80) / 0.01)  # r = min(gamma, 0.99)
    with pytest.raises(ValueError, match="gamma"):
        q_cutoff_floor(1.0, 50)


def observe_all(controller: CutoffController, successes, lowest_q=None) -> list[float]:
    cutoffs = []
    for success in successes:
        controller.observe(success, lowest_q)
        cutoffs.append(controller.cutoff)
    return cutoffs


def test_cutoff_moves_once_a_window_of_ten_episodes_is_full_and_is_capped_at_the_initial_cutoff():
    controller = CutoffController(floor=FETCH_FLOOR)
    assert controller.cutoff == -3.0
    # Nine successes: the window is not full yet; the tenth moves the cutoff down and empties the window.
    assert observe_all(controller, [True] * 10) == [-3.0] * 9 + [-4.0]
    assert observe_all(controller, [True] * 10) == [-4.0] * 9 + [-5.0]
    # Ten failures per step back up; 7 of 10 is enough to go down, 3 of 10 few enough to go up.
    assert observe_all(controller, [False] * 10)[-1] == -4.0
    assert observe_all(controller, [True] * 7 + [False] * 3)[-1] == -5.0
    assert observe_all(controller, [True] * 3 + [False] * 7)[-1] == -4.0
    assert observe_all(controller, [False] * 20)[-1] == -3.0
    assert observe_all(controller, [False] * 10)[-1] == -3.0  # capped at the initial cutoff


def test_cutoff_window_slides_between_the_thresholds():
    controller = CutoffController(floor=FETCH_FLOOR)
    # 6 of 10: no move, the window stays full; the next success drops the oldest failure: 7 of 10, a move.
    assert observe_all(controller, [False] * 4 + [True] * 6) == [-3.0] * 10
    assert observe_all(controller, [True]) == [-4.0]
    # The window was emptied: nine more successes do not move it again.
    assert observe_all(controller, [True] * 9) == [-4.0] * 9


def test_cutoff_falls_to_the_floor_without_candidate_values():
    controller = CutoffController(floor=FETCH_FLOOR)
    cutoffs = observe_all(controller, [True] * 250)
    assert cutoffs[239] == -27.0  # 24 moves
    assert cutoffs[249] == pytest.approx(FETCH_FLOOR)  # the 25th stops at the floor
    observe_all(controller, [True] * 10)
    assert controller.cutoff == pytest.approx(FETCH_FLOOR)
    assert observe_all(controller, [False] * 10)[-1] == pytest.approx(FETCH_FLOOR + 1.0)


def test_cutoff_does_not_fall_below_the_lowest_candidate_value():
    controller = CutoffController(floor=FETCH_FLOOR)
    ends = [observe_all(controller, [True] * 10, lowest_q=-5.5)[-1] for _ in range(4)]
    assert ends == [-4.0, -5.0, -5.5, -5.5]
    assert controller.lower_bound == -5.5
    # Rising is bounded by the initial cutoff only.
    ends = [observe_all(controller, [False] * 10, lowest_q=-5.5)[-1] for _ in range(3)]
    assert ends == [-4.5, -3.5, -3.0]
    # The bound takes in a candidate value at a check only (a full window), and stops at the floor.
    observe_all(controller, [True, False] * 4 + [True], lowest_q=-40.0)
    assert controller.lower_bound == -5.5
    observe_all(controller, [False], lowest_q=-40.0)
    assert controller.lower_bound == pytest.approx(FETCH_FLOOR) and controller.cutoff == -3.0


def test_cutoff_starts_at_a_floor_above_the_initial_cutoff_and_stays():
    controller = CutoffController(floor=-2.0, initial=-3.0)
    assert controller.cutoff == -2.0
    assert observe_all(controller, [True] * 10 + [False] * 10) == [-2.0] * 20


def test_cutoff_state_dict_round_trip_continues_identically():
    rng = np.random.default_rng(6)
    first = CutoffController(floor=FETCH_FLOOR)
    observe_all(first, rng.random(37) < 0.8, lowest_q=-8.0)
    second = CutoffController(floor=FETCH_FLOOR)
    second.load_state_dict(first.state_dict())
    assert second.state_dict() == first.state_dict()
    more = rng.random(60) < 0.5
    assert observe_all(second, more, lowest_q=-8.0) == observe_all(first, more, lowest_q=-8.0)
    with pytest.raises(ValueError, match="window"):
        CutoffController(floor=FETCH_FLOOR, window=5).load_state_dict(first.state_dict())


def test_cutoff_controller_refuses_bad_settings():
    with pytest.raises(ValueError, match="lower < upper"):
        CutoffController(floor=FETCH_FLOOR, lower=0.7, upper=0.3)
    with pytest.raises(ValueError, match="window"):
        CutoffController(floor=FETCH_FLOOR, window=0)
    with pytest.raises(ValueError, match="NaN"):
        CutoffController(floor=FETCH_FLOOR).observe(True, math.nan)


def test_intrinsic_success_counts_any_step_after_the_first_state():
    achieved = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.5, 0.0, 0.0], [0.2, 0.0, 0.0]])
    assert pursued_goal_reached(achieved, np.array([0.52, 0.0, 0.0]), 0.05)  # reached midway, left again
    assert not pursued_goal_reached(achieved, np.array([0.0, 0.01, 0.0]), 0.05)  # only the state before acting
    assert not pursued_goal_reached(achieved, np.array([0.55, 0.0, 0.0]), 0.05)  # 0.05 away: not strictly within


# --- the actor's choice -------------------------------------------------------------------------------------------

CANDIDATES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def test_mega_picks_the_rarest_candidate_at_or_above_the_cutoff():
    log_density = np.array([-1.0, -5.0, -3.0, -4.0])
    q_values = np.array([-2.0, -10.0, -4.0, -3.0])
    # Candidate 1 is the rarest but out of reach, 2 is below the cutoff; of 0 and 3 (Q = cutoff counts), 3 is rarer.
    assert choose_mega_goal(CANDIDATES, log_density, q_values, -3.0) == 3
    # A lower cutoff lets the rarest one in.
    assert choose_mega_goal(CANDIDATES, log_density, q_values, -10.0) == 1


def test_mega_picks_the_highest_value_when_no_candidate_is_reachable():
    log_density = np.array([-1.0, -5.0, -3.0, -4.0])
    assert choose_mega_goal(CANDIDATES, log_density, np.array([-5.0, -4.0, -9.0, -7.0]), -3.0) == 1


def test_mega_breaks_ties_towards_the_first_and_accepts_zero_density():
    assert choose_mega_goal(CANDIDATES, np.array([-2.0, -4.0, -4.0, -1.0]), np.zeros(4), -3.0) == 1
    assert choose_mega_goal(CANDIDATES, np.array([-2.0, -np.inf, -4.0, -1.0]), np.zeros(4), -3.0) == 1


def test_mega_refuses_mismatched_or_invalid_inputs():
    with pytest.raises(ValueError, match="one log density and one Q"):
        choose_mega_goal(CANDIDATES, np.zeros(3), np.zeros(4), -3.0)
    with pytest.raises(ValueError, match="Q values"):
        choose_mega_goal(CANDIDATES, np.zeros(4), np.array([0.0, math.nan, 0.0, 0.0]), -3.0)
    with pytest.raises(ValueError, match="log densities"):
        choose_mega_goal(CANDIDATES, np.array([0.0, math.nan, 0.0, 0.0]), np.zeros(4), -3.0)
    with pytest.raises(ValueError, match="N >= 1"):
        choose_mega_goal(np.zeros((0, 3)), np.zeros(0), np.zeros(0), -3.0)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 120), cutoff=st.floats(-20.0, -1.0))
def test_mega_agrees_with_mrls_softmax_scoring(seed, n, cutoff):
    rng = np.random.default_rng(seed)
    log_density = rng.uniform(-30.0, 5.0, n)  # a range where mrl's softmax does not underflow
    q_values = rng.uniform(-25.0, 0.0, n)
    candidates = rng.standard_normal((n, 3))
    assert choose_mega_goal(candidates, log_density, q_values, cutoff) == mrl_choice(log_density, q_values, cutoff)


def test_omega_keeps_the_reachable_desired_goal_at_alpha_one_and_never_an_unreachable_one():
    rng = np.random.default_rng(7)
    desired, mega = np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0])
    for _ in range(200):
        goal, explored = choose_omega_goal(desired, -3.0, mega, 1.0, -3.0, rng)  # Q = cutoff: reachable
        assert not explored and goal is desired
    for _ in range(200):
        goal, explored = choose_omega_goal(desired, -3.5, mega, 1.0, -3.0, rng)
        assert explored and goal is mega
    for _ in range(200):
        assert choose_omega_goal(desired, 0.0, mega, 0.0, -3.0, rng)[1]  # alpha 0: pure MEGA


def test_omega_keeps_the_desired_goal_with_probability_alpha_and_draws_once_per_call():
    rng = np.random.default_rng(8)
    desired, mega = np.zeros(3), np.ones(3)
    kept = [not choose_omega_goal(desired, -1.0, mega, 0.3, -3.0, rng)[1] for _ in range(20_000)]
    assert np.mean(kept) == pytest.approx(0.3, abs=0.015)  # 4.6 standard errors
    # The same stream whether or not the desired goal is reachable.
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    choose_omega_goal(desired, -1.0, mega, 0.5, -3.0, a)
    choose_omega_goal(desired, -9.0, mega, 0.5, -3.0, b)
    assert a.random() == b.random()


def test_omega_refuses_an_alpha_outside_zero_one():
    with pytest.raises(ValueError, match="alpha"):
        choose_omega_goal(np.zeros(3), 0.0, np.ones(3), 1.5, -3.0, np.random.default_rng(0))
