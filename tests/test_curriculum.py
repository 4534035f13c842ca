"""The curriculum core: goal buffers, KDE densities, Eq. 2-6, goal augmentation, epsilon and the goal strategies."""

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dcrl.core.config import BandwidthRule, CurriculumConfig, Ranking, RunConfig, Strategy
from dcrl.core.data import Episode
from dcrl.core.envs import task_spec
from dcrl.core.errors import ConfigError
from dcrl.services.curriculum import (
    DensityCurriculum,
    GoalBuffer,
    GoalDensityModel,
    GoalStrategy,
    NoCurriculum,
    TestSuccessWindow,
    achieved_goal_sample_probability,
    augment_goals,
    element_wise_entropy,
    explore_ratio,
    make_goal_strategy,
    normalized_entropy,
    rank_by_density,
    rank_by_entropy,
    sample_achieved_goals,
    top_exploration_goals,
)
from dcrl.services.curriculum.density import rule_of_thumb_bandwidth

PUSH = task_spec("FetchPush-v4")
TABLE_CENTRE = np.array([1.34, 0.75, 0.42489222])


# --- GoalBuffer -------------------------------------------------------------------------------------------------


def test_goal_buffer_evicts_the_oldest_goal_first():
    buffer = GoalBuffer(capacity=3, goal_dim=2)
    for value in range(1, 5):
        buffer.add(np.array([value, -value]))
    assert len(buffer) == 3
    np.testing.assert_array_equal(buffer.goals(), [[2, -2], [3, -3], [4, -4]])
    buffer.add(np.array([[5, -5], [6, -6]]))
    np.testing.assert_array_equal(buffer.goals(), [[4, -4], [5, -5], [6, -6]])


def test_goal_buffer_keeps_the_newest_of_a_batch_larger_than_itself():
    buffer = GoalBuffer(capacity=3, goal_dim=1)
    buffer.add(np.arange(7, dtype=np.float32)[:, None])
    np.testing.assert_array_equal(buffer.goals()[:, 0], [4, 5, 6])


def test_goal_buffer_returns_a_float32_copy_and_refuses_wrong_shapes():
    buffer = GoalBuffer(capacity=4, goal_dim=3)
    assert buffer.goals().shape == (0, 3) and buffer.goals().dtype == np.float32
    buffer.add(np.ones((2, 3)))
    stored = buffer.goals()
    stored[:] = 7.0
    np.testing.assert_array_equal(buffer.goals(), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        buffer.add(np.ones((2, 2)))


# --- GoalDensityModel -------------------------------------------------------------------------------------------


def test_density_model_matches_a_hand_computed_gaussian_kde():
    goals = np.array([[0.0, 1.0], [1.0, 3.0], [2.0, 2.0]])
    bandwidth = 0.7
    model = GoalDensityModel(bandwidth)
    model.fit(goals)
    query = np.array([[0.5, 2.0], [3.0, 0.0]])

    mean, std = goals.mean(axis=0), goals.std(axis=0)
    standardized_goals, standardized_query = (goals - mean) / std, (query - mean) / std
    expected = []
    for point in standardized_query:
        squared = ((standardized_goals - point) ** 2).sum(axis=1)
        kernels = np.exp(-squared / (2 * bandwidth**2)) / (2 * math.pi * bandwidth**2)
        expected.append(kernels.mean())
    np.testing.assert_allclose(model.density(query), expected, rtol=1e-9)


def test_density_model_survives_a_constant_dimension():
    rng = np.random.default_rng(0)
    goals = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), np.full(200, 0.42)])
    model = GoalDensityModel(bandwidth=0.1)
    model.fit(goals)
    density = model.density(goals)
    assert np.isfinite(density).all() and (density > 0).all()
    assert model.peak_density == pytest.approx(density.max())
    # Off the constant plane by far more than the floored std: outside the distribution.
    assert model.density(goals[:1] + [0.0, 0.0, 0.01])[0] < 1e-100


def test_density_model_refuses_use_before_fit():
    model = GoalDensityModel(bandwidth=0.1)
    with pytest.raises(RuntimeError, match="before fit"):
        model.density(np.zeros((1, 3)))
    with pytest.raises(RuntimeError, match="before fit"):
        _ = model.peak_density


# --- Eq. 3-4: achieved-goal sample probability ------------------------------------------------------------------


def test_sample_probability_is_eq_4_by_hand():
    density = np.array([4.0, 3.0, 1.0])
    # rho - rho_min = [3, 2, 0], sum 5: rho_hat = [0.6, 0.4, 0]; p = softmax(1 - rho_hat) = softmax([0.4, 0.6, 1]).
    logits = np.array([0.4, 0.6, 1.0])
    expected = np.exp(logits) / np.exp(logits).sum()
    np.testing.assert_allclose(achieved_goal_sample_probability(density), expected, rtol=1e-12)


def test_equal_densities_give_uniform_probability():
    np.testing.assert_allclose(achieved_goal_sample_probability(np.full(5, 2.5)), np.full(5, 0.2))


def test_sparse_tail_of_achieved_goals_is_likelier_than_the_dense_cluster():
    rng = np.random.default_rng(1)
    cluster = rng.normal(0.0, 0.01, size=(60, 3))
    tail = np.array([[0.3, 0.0, 0.0], [0.0, 0.4, 0.0], [0.35, 0.35, 0.0], [0.0, 0.0, 0.5]])
    goals = np.concatenate([cluster, tail])
    model = GoalDensityModel(bandwidth=0.2)
    model.fit(goals)
    density = model.density(goals)
    probability = achieved_goal_sample_probability(density)

    assert probability[60:].min() > probability[:60].max()
    normalized = (density - density.min()) / (density - density.min()).sum()
    np.testing.assert_allclose(probability, np.exp(1 - normalized) / np.exp(1 - normalized).sum(), rtol=1e-10)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 40), elements=st.floats(0.0, 1e12, allow_nan=False)))
def test_sample_probability_is_a_distribution_that_favours_low_density(density):
    probability = achieved_goal_sample_probability(density)
    assert (probability > 0).all()
    assert probability.sum() == pytest.approx(1.0)
    order = np.argsort(density, kind="stable")
    assert (np.diff(probability[order]) <= 1e-15).all()


def test_achieved_goals_are_sampled_with_replacement_by_probability():
    goals = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]], dtype=np.float32)
    drawn = sample_achieved_goals(goals, np.array([0.9, 0.1, 0.0]), 20_000, np.random.default_rng(2))
    assert drawn.shape == (20_000, 2)
    assert not (drawn == 2.0).any()
    assert (drawn[:, 0] == 0.0).mean() == pytest.approx(0.9, abs=0.01)
    # More draws than goals: only possible with replacement.
    assert sample_achieved_goals(goals, np.full(3, 1 / 3), 10, np.random.default_rng(0)).shape == (10, 2)


# --- Goal augmentation ------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    selected=arrays(np.float32, st.tuples(st.integers(1, 8), st.just(3)), elements=st.floats(-2.0, 2.0, width=32)),
    radius=st.floats(0.0, 0.05),
    table_top=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_every_augmented_goal_lies_within_delta_of_a_selected_goal(selected, radius, table_top, seed):
    augmented = augment_goals(selected, 32, radius, table_top, np.random.default_rng(seed))
    assert augmented.shape == (32, 3) and augmented.dtype == np.float32
    distance = np.linalg.norm(augmented[:, None, :].astype(np.float64) - selected[None, :, :], axis=2).min(axis=1)
    assert (distance <= radius + 1e-6).all()
    if table_top:
        assert np.isin(augmented[:, 2], selected[:, 2]).all()


def test_table_top_augmentation_is_a_disk_with_zero_height_offset():
    source = TABLE_CENTRE[None, :].astype(np.float32)
    augmented = augment_goals(source, 4000, 0.03, True, np.random.default_rng(3)).astype(np.float64)
    offset = augmented - source
    assert (augmented[:, 2] == source[0, 2]).all()
    radius = np.linalg.norm(offset[:, :2], axis=1)
    assert radius.max() <= 0.03 + 1e-6
    # Uniform in a disk of radius R: E[r] = 2R/3.
    assert radius.mean() == pytest.approx(0.02, rel=0.03)


def test_in_air_augmentation_is_uniform_in_a_ball():
    source = np.zeros((1, 3), dtype=np.float32)
    offset = augment_goals(source, 4000, 0.03, False, np.random.default_rng(4)).astype(np.float64)
    radius = np.linalg.norm(offset, axis=1)
    assert radius.max() <= 0.03 + 1e-7
    assert radius.mean() == pytest.approx(0.0225, rel=0.03)  # uniform in a ball: E[r] = 3R/4
    assert (offset[:, 2] > 0.01).any() and (offset[:, 2] < -0.01).any()


# --- Eq. 5-6: ranking by the desired-goal density ---------------------------------------------------------------


def test_normalized_entropy_is_eq_6_by_hand():
    probability = np.array([1.0, 1 / math.e, 0.5, 0.0])
    entropy = np.array([0.0, 1 / math.e, 0.5 * math.log(2), 0.0])
    np.testing.assert_allclose(element_wise_entropy(probability), entropy, atol=1e-15)
    np.testing.assert_allclose(normalized_entropy(probability), entropy / entropy.sum(), atol=1e-15)
    np.testing.assert_allclose(normalized_entropy(np.array([0.0, 1.0])), [0.5, 0.5])


def test_entropy_ranking_prefers_the_edge_and_density_ranking_the_centre():
    peak = 2.5  # a KDE density above 1: raw -p log p would be negative at the centre
    centre, edge, far = peak, peak / math.e, peak * 1e-6
    density = np.array([centre, edge, far])
    np.testing.assert_array_equal(rank_by_entropy(density, peak), [1, 2, 0])
    np.testing.assert_array_equal(rank_by_density(density), [0, 1, 2])
    # Independent of the KDE's scale.
    np.testing.assert_array_equal(rank_by_entropy(density * 1e-3, peak * 1e-3), [1, 2, 0])


def test_entropy_ranking_on_a_fitted_desired_distribution():
    rng = np.random.default_rng(5)
    desired = np.column_stack([rng.normal(0, 1, 1000), rng.normal(0, 1, 1000), np.full(1000, 0.42)])
    model = GoalDensityModel(bandwidth=0.3)
    model.fit(desired)
    candidates = np.array([[0.0, 0.0, 0.42], [1.5, 0.0, 0.42], [8.0, 0.0, 0.42]], dtype=np.float32)
    density = model.density(candidates)
    centre, edge, far = candidates

    def top(ranking, k=1):
        return top_exploration_goals(candidates, density, k, ranking, peak_density=model.peak_density)

    np.testing.assert_array_equal(top(Ranking.ENTROPY), [edge])
    np.testing.assert_array_equal(top(Ranking.ENTROPY, k=3)[2], far)
    np.testing.assert_array_equal(top(Ranking.DENSITY, k=3), [centre, edge, far])
    assert top(Ranking.DENSITY, k=10).shape == (3, 3)  # fewer candidates than k: all of them


def test_entropy_ranking_at_the_default_bandwidth_puts_the_edge_of_a_square_first():
    # Section IV.B: Ours_E ranks "goals at the boundary of the desired distribution" first, neither the dense
    # interior nor the far outside. 1000 desired goals uniform on [-1, 1]^2, 384 candidates (|B_ag u B_aug|) uniform
    # on [-2, 2]^2: 20% of them lie in the edge band 0.8 <= max|g| <= 1.2 and 6% deep inside (max|g| < 0.5). At
    # bandwidth 0.1 KDE noise gives interior goals p near 1/e: about 43% of the top 100 were in the edge band and
    # 23% deep inside (benchmarks/ranking_bandwidth.py).
    bandwidth = CurriculumConfig().bandwidth
    radius = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        desired, candidates = rng.uniform(-1, 1, (1000, 2)), rng.uniform(-2, 2, (384, 2))
        model = GoalDensityModel(bandwidth)
        model.fit(desired)
        top = rank_by_entropy(model.density(candidates), model.peak_density)[:100]
        radius.append(np.abs(candidates[top]).max(axis=1))
    r = np.concatenate(radius)
    assert ((r >= 0.8) & (r <= 1.2)).mean() >= 0.6  # most at the edge (the band holds 77 of the 384)
    assert (r < 0.5).mean() <= 0.1  # few deep inside
    assert r.max() < 1.5  # none far outside


def test_bandwidth_rules_of_thumb_by_hand():
    assert rule_of_thumb_bandwidth(BandwidthRule.SCOTT, 1000, 2) == pytest.approx(1000 ** (-1 / 6))
    assert rule_of_thumb_bandwidth(BandwidthRule.SILVERMAN, 1000, 3) == pytest.approx(1250 ** (-1 / 7))
    # d counts the dimensions the goals spread over: a constant table height is not one of them.
    rng = np.random.default_rng(0)
    on_table = np.column_stack([rng.uniform(-1, 1, (1000, 2)), np.full(1000, 0.42)])
    model = GoalDensityModel("scott", min_std=0.05)
    model.fit(on_table)
    assert model.fitted_bandwidth == pytest.approx(1000 ** (-1 / 6))
    model.fit(on_table[:64])
    assert model.fitted_bandwidth == pytest.approx(64 ** (-1 / 6))  # resolved anew at each fit
    with pytest.raises(ValueError, match="scott, silverman"):
        GoalDensityModel("cv")


def test_config_bandwidth_is_a_number_or_a_rule_name():
    assert RunConfig().to_dict()["curriculum"]["bandwidth"] == "scott"
    for value in (0.25, "silverman"):
        config = RunConfig.from_dict({"curriculum": {"bandwidth": value}})
        config.validate()
        assert RunConfig.from_dict(config.to_dict()) == config
    for value in ("cv", -0.1, 0.0):
        with pytest.raises(ConfigError, match="curriculum.bandwidth.*'scott', 'silverman'"):
            RunConfig.from_dict({"curriculum": {"bandwidth": value}}).validate()


# --- epsilon ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("test_success", "factor"), [(0.0, 1.0), (0.5, math.exp(-1)), (1.0, math.exp(-2))])
def test_explore_ratio_decays_with_test_success(test_success, factor):
    assert explore_ratio(0.5, test_success) == pytest.approx(0.5 * factor)


def test_explore_ratio_refuses_a_success_rate_outside_zero_to_one():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        explore_ratio(0.5, 1.5)


# --- Goal strategies --------------------------------------------------------------------------------------------


def push_episode(rng, goal=None, exploration=False):
    """A block pushed in a straight line from a random start on the table; the task goal is uniform on the table."""
    start = TABLE_CENTRE + [*rng.uniform(-0.15, 0.15, 2), 0.0]
    end = start + [*rng.uniform(-0.1, 0.1, 2), 0.0]
    path = np.linspace(start, end, PUSH.max_episode_steps + 1).astype(np.float32)
    desired_goal = (TABLE_CENTRE + [*rng.uniform(-0.15, 0.15, 2), 0.0]).astype(np.float32)
    steps = PUSH.max_episode_steps
    return Episode(
        observation=np.zeros((steps + 1, PUSH.observation_dim), dtype=np.float32),
        achieved_goal=path,
        action=np.zeros((steps, PUSH.action_dim), dtype=np.float32),
        goal=desired_goal if goal is None else np.asarray(goal, dtype=np.float32),
        desired_goal=desired_goal,
        success=False,
        exploration=exploration,
        policy_version=0,
    )


def curriculum(episodes=20, seed=0, **changes):
    config = dataclasses.replace(CurriculumConfig(refit_every_episodes=5), **changes)
    strategy = DensityCurriculum(config, PUSH, alpha=0.5, seed=seed)
    rng = np.random.default_rng(100)
    for _ in range(episodes):
        strategy.observe_episode(push_episode(rng))
    return strategy


def rows_in(rows, pool):
    return (np.abs(rows[:, None, :] - pool[None, :, :]).max(axis=2) == 0).any(axis=1)


def test_before_the_first_fit_the_state_is_empty():
    state = curriculum(episodes=9).state()
    assert state.version == 0
    assert state.epsilon == pytest.approx(0.5)  # no test yet: p_s = 0
    for goals in (state.payload.exploration_goals, state.payload.augmentation_goals):
        assert goals.shape == (0, 3) and goals.dtype == np.float32


def test_refits_at_the_first_chance_then_every_refit_interval():
    strategy = curriculum(episodes=10)
    assert strategy.state().version == 1  # ten desired goals: enough for a first fit
    rng = np.random.default_rng(7)
    for _ in range(4):
        strategy.observe_episode(push_episode(rng))
    assert strategy.state().version == 1
    strategy.observe_episode(push_episode(rng))
    assert strategy.state().version == 2


def test_a_fit_publishes_exploration_goals_from_b_ag_and_b_aug():
    strategy = curriculum()
    state = strategy.state()
    assert state.payload.exploration_goals.shape == (100, 3) and state.payload.exploration_goals.dtype == np.float32
    assert (
        state.payload.augmentation_goals.shape == (256 + 128, 3)
        and state.payload.augmentation_goals.dtype == np.float32
    )
    assert rows_in(state.payload.exploration_goals, state.payload.augmentation_goals).all()
    assert len(np.unique(state.payload.exploration_goals, axis=0)) == 100
    assert rows_in(state.payload.augmentation_goals[:256], strategy.achieved_goal_buffer.goals()).all()  # B_ag


def test_epsilon_follows_the_test_success_over_the_window():
    strategy = curriculum()
    assert strategy.config.test_success_window == 160  # the paper's test episodes per epoch
    strategy.observe_test_success(0.5, 10)
    state = strategy.state()
    assert state.test_success == 0.5
    assert state.epsilon == pytest.approx(0.5 * math.exp(-1))
    # 10 more episodes, all successful: p_s over the 20 seen is 0.75, not the latest 1.0.
    strategy.observe_test_success(1.0, 10)
    assert strategy.state().test_success == pytest.approx(0.75)
    assert strategy.state().epsilon == pytest.approx(0.5 * math.exp(-1.5))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        strategy.observe_test_success(float("nan"), 10)
    with pytest.raises(ValueError, match="episodes >= 1"):
        strategy.observe_test_success(0.5, 0)


def test_test_success_window_by_hand():
    window = TestSuccessWindow(100)
    assert window.success_rate() == 0.0 and len(window) == 0  # no test yet: epsilon = alpha
    window.add(0.0, 60)
    window.add(1.0, 30)
    assert window.success_rate() == pytest.approx(30 / 90) and len(window) == 90  # fewer than 100 seen: all
    # 120 seen: the latest 100 are 10 of the first result (0 successes), all 30 + 30 of the later ones.
    window.add(0.5, 30)
    assert window.success_rate() == pytest.approx((0.0 * 10 + 1.0 * 30 + 0.5 * 30) / 100)
    assert len(window) == 100
    # The first result no longer reaches into the window once the newer ones fill it: dropped.
    window.add(0.25, 40)
    assert [episodes for _, episodes in window.state_dict()["results"]] == [30, 30, 40]
    assert window.success_rate() == pytest.approx((30 * 1.0 + 30 * 0.5 + 40 * 0.25) / 100)
    # One result larger than the window: only its rate counts.
    window.add(0.9, 160)
    assert window.success_rate() == pytest.approx(0.9)
    assert window.state_dict()["results"] == [[0.9, 160]]


def test_test_success_window_damps_noise_and_resumes_from_plain_data():
    rng = np.random.default_rng(0)
    window, rates = TestSuccessWindow(160), []
    for _ in range(200):  # epochs of 10 test episodes at a true success of 0.5
        window.add(float(rng.binomial(10, 0.5)) / 10, 10)
        rates.append(window.success_rate())
    steady = np.array(rates[16:])
    assert steady.std() < 0.06  # a 10-episode rate has std 0.16; 160 episodes about 0.04
    restored = TestSuccessWindow(160)
    restored.load_state_dict(json.loads(json.dumps(window.state_dict())))
    assert restored.success_rate() == window.success_rate() and len(restored) == len(window) == 160
    with pytest.raises(ValueError, match="160 episodes"):
        TestSuccessWindow(100).load_state_dict(window.state_dict())
    with pytest.raises(ValueError, match=">= 1"):
        TestSuccessWindow(0)


def test_goal_exploration_off_gives_epsilon_zero():
    state = curriculum(goal_exploration=False).state()
    assert state.epsilon == 0.0 and state.payload.exploration_goals.shape == (100, 3)


def test_goal_augmentation_off_gives_no_augmented_goals():
    strategy = curriculum(goal_augmentation=False)
    state = strategy.state()
    assert state.payload.augmentation_goals.shape == (256, 3)
    achieved = strategy.achieved_goal_buffer.goals()
    assert rows_in(state.payload.augmentation_goals, achieved).all()
    assert rows_in(state.payload.exploration_goals, achieved).all()


def test_transition_augmentation_off_gives_empty_augmentation_goals():
    state = curriculum(transition_augmentation=False).state()
    assert state.payload.augmentation_goals.shape == (0, 3) and state.payload.augmentation_goals.dtype == np.float32
    assert state.payload.exploration_goals.shape == (100, 3)


def test_density_ranking_keeps_denser_goals_than_entropy_ranking():
    # A wide bandwidth: with a few dozen desired goals and bandwidth 0.1 nearly every candidate lies between the
    # KDE's spikes (p << 1/e), where entropy and density order goals alike.
    by_entropy = curriculum(episodes=40, ranking=Ranking.ENTROPY, bandwidth=0.5)
    by_density = curriculum(episodes=40, ranking=Ranking.DENSITY, bandwidth=0.5)
    model = by_density.desired_model
    # Same seed and episodes: the same candidates, so Ours_D's top 100 are the densest of them.
    candidates = by_density.state().payload.augmentation_goals
    np.testing.assert_array_equal(by_entropy.state().payload.augmentation_goals, candidates)
    entropy_density = model.density(by_entropy.state().payload.exploration_goals)
    density_density = model.density(by_density.state().payload.exploration_goals)
    left_out = model.density(candidates[~rows_in(candidates, by_density.state().payload.exploration_goals)])
    assert density_density.min() >= left_out.max()
    assert density_density.mean() > entropy_density.mean()
    # Ours_E leaves out the centre: the densest candidates are not among its goals.
    assert entropy_density.max() < density_density.max()


def test_desired_goal_buffer_holds_the_task_goals_not_the_pursued_goals():
    strategy = DensityCurriculum(CurriculumConfig(), PUSH, alpha=0.5, seed=0)
    rng = np.random.default_rng(8)
    episodes = [push_episode(rng, goal=[2.0, 2.0, 0.9], exploration=True) for _ in range(3)]
    for episode in episodes:
        strategy.observe_episode(episode)
    np.testing.assert_array_equal(strategy.desired_goal_buffer.goals(), [e.desired_goal for e in episodes])


def test_achieved_goal_buffer_takes_a_spread_of_each_episodes_achieved_goals():
    strategy = DensityCurriculum(CurriculumConfig(), PUSH, alpha=0.5, seed=0)
    episode = push_episode(np.random.default_rng(9))
    strategy.observe_episode(episode)
    stored = strategy.achieved_goal_buffer.goals()
    assert len(stored) == 10
    np.testing.assert_array_equal(stored[[0, -1]], episode.achieved_goal[[0, -1]])
    assert rows_in(stored, episode.achieved_goal).all()


def test_same_seed_gives_the_same_state():
    first, second, other = curriculum(seed=3).state(), curriculum(seed=3).state(), curriculum(seed=4).state()
    np.testing.assert_array_equal(first.payload.exploration_goals, second.payload.exploration_goals)
    np.testing.assert_array_equal(first.payload.augmentation_goals, second.payload.augmentation_goals)
    assert not np.array_equal(first.payload.augmentation_goals, other.payload.augmentation_goals)


def test_no_curriculum_publishes_nothing():
    strategy = NoCurriculum(PUSH)
    rng = np.random.default_rng(11)
    for _ in range(30):
        strategy.observe_episode(push_episode(rng))
    strategy.observe_test_success(0.25, 10)
    state = strategy.state()
    assert (state.version, state.epsilon, state.test_success) == (0, 0.0, 0.25)
    assert state.payload is None


def test_make_goal_strategy_follows_the_config():
    dcrl = make_goal_strategy(RunConfig(env_id="FetchSlide-v4", seed=2))
    assert isinstance(dcrl, DensityCurriculum) and isinstance(dcrl, GoalStrategy)
    assert dcrl.alpha == 0.2 and dcrl.state().epsilon == pytest.approx(0.2)
    her = make_goal_strategy(RunConfig(curriculum=CurriculumConfig(strategy=Strategy.HER)))
    assert isinstance(her, NoCurriculum) and isinstance(her, GoalStrategy)


def test_a_curriculum_restored_from_its_state_dict_continues_exactly(tmp_path):
    from dcrl.core.checkpoint import load_checkpoint, save_atomically

    original = curriculum(episodes=23)  # mid refit interval: episodes_since_fit = 3
    original.observe_test_success(0.25, 40)
    save_atomically(original.state_dict(), tmp_path / "curriculum.pt")  # through a weights-only file, as resumed
    restored = DensityCurriculum(dataclasses.replace(CurriculumConfig(refit_every_episodes=5)), PUSH, 0.5, seed=9)
    restored.load_state_dict(load_checkpoint(tmp_path / "curriculum.pt"))
    rng = np.random.default_rng(7)
    for _ in range(12):  # two more refits, each drawing from the restored generator
        episode = push_episode(rng)
        original.observe_episode(episode)
        restored.observe_episode(episode)
    original.observe_test_success(0.5, 40)
    restored.observe_test_success(0.5, 40)
    a, b = original.state(), restored.state()
    assert a.version == b.version and a.epsilon == b.epsilon == 0.5 * math.exp(-2 * 0.375)  # (10 + 20) / 80
    np.testing.assert_array_equal(a.payload.exploration_goals, b.payload.exploration_goals)
    np.testing.assert_array_equal(a.payload.augmentation_goals, b.payload.augmentation_goals)
    with pytest.raises(ValueError, match="strategy 'dcrl'.*'her'"):
        NoCurriculum(PUSH).load_state_dict(original.state_dict())
