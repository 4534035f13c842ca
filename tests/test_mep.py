"""MEP: trajectory features, the curriculum's trajectory buffer and mixture fit, the learner's rank priorities."""

import math
import types
import warnings

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.stats import rankdata
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import BayesianGaussianMixture

from dcrl.core.data import TrajectoryDensity
from dcrl.core.trajectories import GaussianMixtureParameters, trajectory_features
from dcrl.services.curriculum.trajectory_density import TrajectoryBuffer, fit_trajectory_mixture, mixture_parameters
from dcrl.services.learner.priorities import EpisodePriorities, mixture_log_density, rank_priorities
from dcrl.services.learner.sampling import draw_indices


def reference_priorities(log_density: np.ndarray, temperature: float) -> np.ndarray:
    """The authors' pipeline, step by step: normalized e, dense rank, power, normalization."""
    e = -np.asarray(log_density, dtype=np.float64)
    e = e - e.min()
    e = np.clip(e, 0, None)
    with np.errstate(invalid="ignore"):  # all equal: 0 / 0, handled by the caller
        e = e / e.sum()
    rank = rankdata(e, method="dense") - 1
    p = np.power(rank, 1 / (temperature + 1e-2))
    return p / p.sum()


def authors_mixture(features: np.ndarray, random_state: int) -> BayesianGaussianMixture:
    """The authors' model, fitted by scikit-learn itself in float64 (unconverged fits of 153 dimensions are fine)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return BayesianGaussianMixture(
            n_components=3,
            covariance_type="full",
            weight_concentration_prior_type="dirichlet_distribution",
            random_state=random_state,
        ).fit(np.asarray(features, dtype=np.float64))


def unit_mixture(dim: int) -> GaussianMixtureParameters:
    """One standard normal component in `dim` dimensions: the density falls with the distance from 0."""
    return GaussianMixtureParameters(
        weights=np.ones(1), log_offsets=np.zeros(1), means=np.zeros((1, dim)), precisions_cholesky=np.eye(dim)[None]
    )


def synthetic_trajectories(n: int, rows: int, rng: np.random.Generator) -> np.ndarray:
    """Achieved-goal paths of three kinds (block still, pushed along x, pushed along y) with noise: (n, rows, 3)."""
    start = np.array([1.3, 0.75, 0.42])
    kind = rng.integers(0, 3, size=n)
    direction = np.array([[0.0, 0.0, 0.0], [0.15, 0.0, 0.0], [0.0, 0.15, 0.0]])[kind]
    progress = np.linspace(0.0, 1.0, rows)
    paths = start + progress[None, :, None] * direction[:, None, :]
    return (paths + 0.01 * rng.standard_normal((n, rows, 3))).astype(np.float32)


# --- trajectory_features and TrajectoryBuffer -------------------------------------------------------------------


def test_trajectory_features_flatten_each_trajectory_step_by_step():
    achieved = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    features = trajectory_features(achieved)
    assert features.shape == (2, 12)
    # Row-major: step t's goal occupies columns 3t .. 3t + 2, unscaled.
    np.testing.assert_array_equal(features[1, 6:9], achieved[1, 2])
    np.testing.assert_array_equal(features[0], np.arange(12))
    with pytest.raises(ValueError, match="episodes, T \\+ 1, goal_dim"):
        trajectory_features(achieved[0])


def test_trajectory_buffer_forgets_the_oldest_trajectory_first():
    buffer = TrajectoryBuffer(capacity=3, trajectory_length=2, goal_dim=1)
    assert buffer.features().shape == (0, 2)
    for value in range(1, 6):
        buffer.add(np.array([[value], [10 * value]]))
    assert len(buffer) == 3
    np.testing.assert_array_equal(buffer.features(), [[3, 30], [4, 40], [5, 50]])
    np.testing.assert_array_equal(buffer.trajectories()[:, :, 0], [[3, 30], [4, 40], [5, 50]])
    with pytest.raises(ValueError, match=r"shape \(2, 1\)"):
        buffer.add(np.zeros((3, 1)))


def test_trajectory_buffer_round_trips_through_its_state_dict():
    buffer = TrajectoryBuffer(capacity=3, trajectory_length=2, goal_dim=2)
    for value in range(4):
        buffer.add(np.full((2, 2), value))
    state = buffer.state_dict()
    assert isinstance(state["achieved_goal"], np.ndarray)
    restored = TrajectoryBuffer(capacity=3, trajectory_length=2, goal_dim=2)
    restored.load_state_dict(state)
    for twin in (buffer, restored):
        twin.add(np.full((2, 2), 9))
    np.testing.assert_array_equal(restored.features(), buffer.features())
    np.testing.assert_array_equal(restored.features()[:, 0], [2, 3, 9])
    with pytest.raises(ValueError, match="capacity"):
        TrajectoryBuffer(capacity=4, trajectory_length=2, goal_dim=2).load_state_dict(state)


# --- mixture log-density ------------------------------------------------------------------------------------------


def test_mixture_log_density_of_one_gaussian_by_hand():
    # One component in one dimension, standard deviation 0.5 (precision Cholesky factor 2), mean 1, offset 0.3:
    # log p(x) = 0.3 + log 2 - log(2 pi) / 2 - (2 (x - 1))^2 / 2.
    params = GaussianMixtureParameters(weights=[1.0], log_offsets=[0.3], means=[[1.0]], precisions_cholesky=[[[2.0]]])
    x = np.array([1.0, 0.0, 2.5])
    expected = 0.3 + math.log(2.0) - 0.5 * math.log(2 * math.pi) - 2.0 * (x - 1.0) ** 2
    np.testing.assert_allclose(mixture_log_density(params, x[:, None]), expected, rtol=1e-12)


def test_mixture_log_density_equals_sklearn_score_samples():
    rng = np.random.default_rng(0)
    features = trajectory_features(synthetic_trajectories(240, rows=6, rng=rng)).astype(np.float64)
    params = fit_trajectory_mixture(features, seed=3)
    model = authors_mixture(features, random_state=3)
    # Training trajectories, new ones, and far-off ones (very low density).
    query = np.concatenate(
        [
            features,
            trajectory_features(synthetic_trajectories(50, rows=6, rng=rng)),
            features[:10] + rng.normal(0.0, 0.5, size=(10, features.shape[1])),
        ]
    )
    expected = model.score_samples(query)
    for chunk_rows in (7, 4096):
        np.testing.assert_allclose(mixture_log_density(params, query, chunk_rows=chunk_rows), expected, rtol=1e-6)
    np.testing.assert_allclose(params.weights, model.weights_)
    # The variational offsets are not log(weights): the plug-in mixture would score differently.
    assert not np.allclose(params.log_offsets, np.log(params.weights))


def test_mixture_log_density_equals_sklearn_on_fetch_sized_trajectories():
    rng = np.random.default_rng(1)
    features = trajectory_features(synthetic_trajectories(200, rows=51, rng=rng))
    assert features.shape == (200, 153)
    model = authors_mixture(features, random_state=0)
    params = mixture_parameters(model)
    assert params.precisions_cholesky.shape == (3, 153, 153) and params.precisions_cholesky.dtype == np.float64
    np.testing.assert_allclose(mixture_log_density(params, features), model.score_samples(features), rtol=1e-6)


def test_the_float32_mixture_on_the_wire_ranks_replay_episodes_as_sklearn_does():
    """The curriculum sends its fit rounded to float32 (TrajectoryDensity); the learner's priorities from it are the
    authors' priorities from sklearn's own float64 score, up to near-ties, on Fetch-sized trajectories where most
    blocks never moved."""
    rng = np.random.default_rng(2)
    paths = synthetic_trajectories(400, rows=51, rng=rng)
    still = rng.random(400) < 0.7
    paths[still] = np.repeat(paths[still, :1], 51, axis=1)  # the block stays where it started
    features = trajectory_features(paths)
    model = authors_mixture(features, random_state=0)
    params = mixture_parameters(model)
    names = ("weights", "log_offsets", "means", "precisions_cholesky")
    wire = TrajectoryDensity(*(getattr(params, name).astype(np.float32) for name in names))
    priorities = EpisodePriorities(len(features))
    assert priorities.set_model(wire)
    priorities.score(np.arange(len(features)), features)

    expected = model.score_samples(features.astype(np.float64))
    log_density = priorities.log_density(len(features))
    np.testing.assert_allclose(log_density, expected, atol=1e-2)
    # Rounding may swap near-ties (docs/strategies.md, MEP: 4% of ranks move by at most 3 on 20,000 episodes).
    moved = np.abs(rankdata(-log_density, "dense") - rankdata(-expected, "dense"))
    assert moved.max() <= 3 and np.mean(moved > 0) <= 0.05
    np.testing.assert_allclose(priorities.probabilities(len(features)), reference_priorities(expected, 1.0), atol=1e-4)


def test_mixture_parameters_refuse_inconsistent_shapes_and_a_lower_factor():
    with pytest.raises(ValueError, match="precisions_cholesky"):
        GaussianMixtureParameters(
            weights=[1.0], log_offsets=[0.0], means=np.zeros((1, 2)), precisions_cholesky=np.eye(3)[None]
        )
    with pytest.raises(ValueError, match="upper triangular"):
        GaussianMixtureParameters(
            weights=[1.0], log_offsets=[0.0], means=np.zeros((1, 2)), precisions_cholesky=[[[1.0, 0.0], [0.5, 1.0]]]
        )
    params = unit_mixture(2)
    with pytest.raises(ValueError):
        params.means[0, 0] = 1.0  # read-only
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        mixture_log_density(params, np.zeros((3, 4)))


def test_fit_needs_at_least_one_trajectory_per_component():
    with pytest.raises(ValueError, match="at least 3 trajectories"):
        fit_trajectory_mixture(np.zeros((2, 6)), seed=0)
    with pytest.raises(ValueError, match="blas_threads"):
        fit_trajectory_mixture(np.zeros((5, 6)), seed=0, blas_threads=0)


# --- rank priorities -----------------------------------------------------------------------------------------------


def test_rank_priorities_by_hand_with_a_tie():
    # e = -log p = [-2, 1, -2, -0.5]: dense ranks 0 (both -2), 2, 0, 1. Exponent 1 / (1 + 0.01).
    p = rank_priorities(np.array([2.0, -1.0, 2.0, 0.5]), temperature=1.0)
    a = 1 / 1.01
    np.testing.assert_allclose(p, np.array([0.0, 2**a, 0.0, 1.0]) / (2**a + 1.0), rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-(10**6), 10**6), min_size=1, max_size=40), st.sampled_from([0.0, 0.5, 1.0, 4.0]))
def test_rank_priorities_equal_the_authors_pipeline(log_density, temperature):
    # Integer-valued log-densities keep the pipeline's e - min e and e / sum exact enough that it ranks them as
    # they are; on arbitrary floats it can round distinct values together ([0, 1, 1e-305] ranks 1e-305 with 0).
    log_density = np.array(log_density, dtype=np.float64) / 4
    expected = reference_priorities(log_density, temperature)
    if not np.isfinite(expected).all():  # all equal: the pipeline divides 0 by 0; ours falls back to uniform
        expected = np.full(len(log_density), 1 / len(log_density))
    np.testing.assert_allclose(rank_priorities(log_density, temperature), expected, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("temperature", [0.0, 0.49, 1.0, 3.0])
def test_temperature_sets_the_exponent_of_the_rank(temperature):
    # Ranks 0, 1, 2: p2 / p1 = 2^(1 / (temperature + 0.01)), and the most common gets 0.
    p = rank_priorities(np.array([3.0, 2.0, 1.0]), temperature)
    assert p[0] == 0.0
    assert math.isclose(p[2] / p[1], 2 ** (1 / (temperature + 0.01)), rel_tol=1e-9)


def test_rank_priorities_are_uniform_when_every_trajectory_is_equally_likely():
    np.testing.assert_array_equal(rank_priorities(np.full(4, -7.5)), np.full(4, 0.25))
    np.testing.assert_array_equal(rank_priorities(np.array([1.0])), [1.0])
    with pytest.raises(ValueError, match="temperature"):
        rank_priorities(np.zeros(3), temperature=-0.5)
    with pytest.raises(ValueError, match="finite"):
        rank_priorities(np.array([0.0, np.inf]))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=60),
    st.floats(0.0, 20.0),
)
@example([5.0] * 10, 1.0)
@example([-1.7e308, 1.7e308, 0.0], 1.0)
@example([-1e300, 1e300, 1.0, 1.0 + 1e-12], 0.0)
def test_rank_priorities_are_a_distribution_for_any_finite_log_densities(log_density, temperature):
    log_density = np.array(log_density)
    p = rank_priorities(log_density, temperature)
    assert p.shape == log_density.shape
    assert np.isfinite(p).all() and (p >= 0).all()
    assert math.isclose(p.sum(), 1.0, rel_tol=1e-12)
    if len(np.unique(log_density)) > 1:
        assert (p[log_density == log_density.max()] == 0).all()


# --- EpisodePriorities -------------------------------------------------------------------------------------------


def test_sampling_is_uniform_before_the_first_model():
    priorities = EpisodePriorities(capacity=10)
    priorities.score(np.array([0, 1]), np.zeros((2, 4)))  # no model yet: nothing to score with
    np.testing.assert_array_equal(priorities.probabilities(7), np.full(7, 1 / 7))
    drawn = draw_indices(priorities.probabilities(7), 7000, np.random.default_rng(0))
    counts = np.bincount(drawn, minlength=7)
    assert counts.sum() == 7000 and len(counts) == 7
    assert (np.abs(counts - 1000) < 150).all()


def test_the_most_common_trajectory_is_never_sampled():
    priorities = EpisodePriorities(capacity=8, temperature=1.0)
    priorities.set_model(unit_mixture(2))
    # Slot 2 sits at the mode; the others at distances 1..5 from it.
    features = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [5.0, 0.0]])
    priorities.score(np.arange(6), features)
    drawn = draw_indices(priorities.probabilities(6), 10_000, np.random.default_rng(1))
    counts = np.bincount(drawn, minlength=6)
    assert counts[2] == 0
    expected = rank_priorities(mixture_log_density(unit_mixture(2), features))
    np.testing.assert_allclose(priorities.probabilities(6), expected, rtol=1e-12)
    np.testing.assert_allclose(counts / 10_000, expected, atol=0.02)


def test_a_new_model_needs_every_stored_slot_scored_again():
    priorities = EpisodePriorities(capacity=5)
    priorities.set_model(unit_mixture(1))
    priorities.score(np.arange(3), np.array([[0.0], [1.0], [2.0]]))
    np.testing.assert_allclose(priorities.probabilities(3), rank_priorities(-np.array([0.0, 1.0, 4.0])))
    priorities.score(np.array([3]), np.array([[3.0]]))  # a newly inserted episode
    assert priorities.probabilities(4)[3] == priorities.probabilities(4).max()
    # A new mixture centred at 3: the old scores are not comparable, so they are dropped until rescored.
    shifted = GaussianMixtureParameters(weights=[1.0], log_offsets=[0.0], means=[[3.0]], precisions_cholesky=[[[1.0]]])
    priorities.set_model(shifted)
    with pytest.raises(ValueError, match="score every stored episode"):
        priorities.probabilities(4)
    priorities.score(np.arange(4), np.array([[0.0], [1.0], [2.0], [3.0]]))
    p = priorities.probabilities(4)
    assert p[3] == 0.0 and p[0] == p.max()


def test_episode_priorities_round_trip_through_their_state_dict():
    priorities = EpisodePriorities(capacity=6, temperature=0.5)
    priorities.set_model(unit_mixture(2))
    priorities.score(np.arange(4), np.array([[0.0, 1.0], [2.0, 0.0], [0.5, 0.5], [3.0, 3.0]]))
    restored = EpisodePriorities(capacity=6, temperature=0.5)
    restored.load_state_dict(priorities.state_dict())
    np.testing.assert_array_equal(restored.probabilities(4), priorities.probabilities(4))
    # The restored mixture scores the next episode as the original would.
    for twin in (priorities, restored):
        twin.score(np.array([4]), np.array([[1.0, 1.0]]))
    np.testing.assert_array_equal(restored.probabilities(5), priorities.probabilities(5))
    with pytest.raises(ValueError, match="replay capacity"):
        EpisodePriorities(capacity=7).load_state_dict(priorities.state_dict())


def test_set_model_takes_any_value_with_the_mixture_arrays():
    # A wire message may carry the arrays in float32: they are converted to float64 parameters once.
    message = types.SimpleNamespace(
        weights=np.ones(1, np.float32),
        log_offsets=np.zeros(1, np.float32),
        means=np.zeros((1, 2), np.float32),
        precisions_cholesky=np.eye(2, dtype=np.float32)[None],
    )
    priorities = EpisodePriorities(capacity=3)
    assert priorities.set_model(message)
    assert isinstance(priorities.params, GaussianMixtureParameters) and priorities.params.means.dtype == np.float64
    priorities.score(np.arange(3), np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    np.testing.assert_allclose(priorities.probabilities(3), rank_priorities(-np.array([0.0, 1.0, 4.0])))
    # The curriculum repeats its mixture in every message until the next fit: the same one again keeps the scores
    # (no rescoring of the whole replay each round), a changed one drops them.
    again = types.SimpleNamespace(**{name: getattr(message, name).copy() for name in vars(message)})
    assert not priorities.set_model(again)
    np.testing.assert_allclose(priorities.probabilities(3), rank_priorities(-np.array([0.0, 1.0, 4.0])))
    again.means = again.means + np.float32(0.5)
    assert priorities.set_model(again)
    with pytest.raises(ValueError, match="score every stored episode"):
        priorities.probabilities(3)
    with pytest.raises(ValueError, match="lacks log_offsets"):
        priorities.set_model(types.SimpleNamespace(weights=1, means=2, precisions_cholesky=3))


def test_episode_priorities_refuse_bad_slots_and_sizes():
    priorities = EpisodePriorities(capacity=4)
    priorities.set_model(unit_mixture(1))
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        priorities.score(np.array([4]), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="distinct"):
        priorities.score(np.array([1, 1]), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="one feature row per slot"):
        priorities.score(np.array([0, 1]), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="n_stored"):
        priorities.probabilities(0)
