"""The strategies' extension points wired together: rollout goal selection, replay selection and priorities, the
critic in the policy message, and each strategy's curriculum payload, serially and through the codec.

The math of each baseline is tested on hand-checkable inputs in test_cher.py, test_mep.py, test_mega.py and
test_hgg.py; here the question is whether the pieces reach each other as each method needs.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dcrl.core.agent.goals import (
    EpisodeStart,
    ExplorationGoals,
    MatchedTaskGoals,
    RarestReachableGoals,
    TaskGoals,
    make_goal_selector,
)
from dcrl.core.agent.policy import Policy, weight_templates
from dcrl.core.agent.rollout import ExplorationNoise, run_episode
from dcrl.core.config import DDPGConfig, RunConfig, Strategy
from dcrl.core.data import CurriculumState, DensityGoals, Episode, GoalCandidates, MatchedTasks, TrajectoryDensity
from dcrl.core.envs import make_env, make_reward_function, place_task, task_spec
from dcrl.core.errors import ConfigError
from dcrl.core.strategies import STRATEGY_PARTS, GoalSource, strategy_parts
from dcrl.core.strategy_config import CherConfig
from dcrl.protocol import WeightMismatchError, decode_curriculum, decode_policy, encode_curriculum, encode_policy
from dcrl.services.curriculum import make_goal_strategy
from dcrl.services.learner import Learner

from .harness import single_worker

torch.set_num_threads(1)

PUSH = task_spec("FetchPush-v4")
SMALL_NETS = DDPGConfig(hidden_size=32, hidden_layers=2, batch_size=64)


def config_of(strategy: Strategy, **sections: object) -> RunConfig:
    return dataclasses.replace(
        single_worker(
            replay={"capacity": 50 * 40},
            mega={"refit_every_episodes": 2},
            curriculum={"strategy": strategy, "refit_every_episodes": 2},
        ),
        ddpg=SMALL_NETS,
        **sections,  # type: ignore[arg-type]
    )


def push_episode(rng: np.random.Generator, moved: float = 0.1) -> Episode:
    """A FetchPush-shaped episode whose block slides `moved` metres in x over the episode."""
    start = np.array([1.3, 0.75, 0.42], np.float32) + rng.uniform(-0.1, 0.1, 3).astype(np.float32) * [1, 1, 0]
    path = start + np.linspace(0, moved, 51, dtype=np.float32)[:, None] * np.array([1, 0, 0], np.float32)
    path = path + rng.normal(0.0, 0.002, path.shape).astype(np.float32)  # the jitter of a simulated block
    goal = (start + rng.uniform(-0.15, 0.15, 3) * [1, 1, 0]).astype(np.float32)
    return Episode(
        observation=rng.normal(0.5, 1.0, (51, PUSH.observation_dim)).astype(np.float32),
        achieved_goal=path.astype(np.float32),
        action=rng.uniform(-1, 1, (50, PUSH.action_dim)).astype(np.float32),
        goal=goal,
        desired_goal=goal.copy(),
        success=False,
        exploration=False,
        policy_version=0,
    )


class TableValuedPolicy:
    """A scripted policy whose value of a goal is minus its distance to a fixed point (has_value: a critic)."""

    version = 1
    has_value = True

    def __init__(self, reachable_from: np.ndarray) -> None:
        self.point = reachable_from

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.zeros(4, np.float32)

    def value(self, observations: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return -10.0 * np.linalg.norm(goals - self.point, axis=1).astype(np.float32)


def test_the_baselines_settings_default_to_their_authors_values() -> None:
    config = RunConfig()
    mega, hgg, cher, mep = config.mega, config.hgg, config.cher, config.mep
    assert (mega.candidates, mega.bandwidth, mega.kde_samples, mega.cutoff, mega.success_window) == (
        100,
        0.1,
        10_000,
        -3.0,
        10,
    )
    assert mega.omega_beta == -3.0
    assert (hgg.pool_size, hgg.tasks_per_match, hgg.distance_weight, hgg.value_scale, hgg.goal_noise) == (
        1000,
        50,
        3.0,
        5.0,
        0.05,
    )
    assert (hgg.min_movement, hgg.distance_resets) == (0.01, 1000)
    assert (cher.candidates_per_group, cher.picks_per_group, cher.samples_per_pick, cher.lambda_base) == (
        128,
        64,
        3,
        1.0001,
    )
    assert cher.lambda_restart_batches == 50 * 40  # the authors' epoch: 50 cycles of 40 updates
    assert (mep.components, mep.temperature) == (3, 1.0)


# --- rollout goal selection ------------------------------------------------------------------------------------


def test_each_strategy_gets_its_rollout_goal_selector() -> None:
    expected = {
        Strategy.HER: TaskGoals,
        Strategy.CHER: TaskGoals,
        Strategy.MEP: TaskGoals,
        Strategy.DCRL: ExplorationGoals,
        Strategy.MEGA: RarestReachableGoals,
        Strategy.OMEGA: RarestReachableGoals,
        Strategy.HGG: MatchedTaskGoals,
    }
    assert set(expected) == set(Strategy)
    for strategy, selector in expected.items():
        assert type(make_goal_selector(config_of(strategy))) is selector


def test_the_strategy_table_has_every_strategy_and_the_critic_goes_where_goals_are_valued() -> None:
    assert set(STRATEGY_PARTS) == set(Strategy)
    for strategy, parts in STRATEGY_PARTS.items():
        valued = parts.goals in (
            GoalSource.RAREST_REACHABLE,
            GoalSource.RAREST_REACHABLE_OR_TASK,
            GoalSource.MATCHED_TASK,
        )
        assert parts.needs_critic is valued, strategy


def test_mega_pursues_the_rarest_candidate_the_critic_still_values() -> None:
    # Four candidates: the rarest (log density -9) is out of reach (value -10 < cutoff -3); the next rarest in reach.
    goals = np.array([[1.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    state = CurriculumState(1, 1.0, 0.0, GoalCandidates(goals, np.array([-9, -5, -7, -1], np.float32), -3.0, 0.0))
    selector = RarestReachableGoals(candidates=64, mix_desired_goal=False)
    policy = TableValuedPolicy(np.zeros(3, np.float32))
    rng = np.random.default_rng(0)
    start = EpisodeStart(np.zeros(25, np.float32), goals[3], state, policy)
    chosen = [selector.choose(start, rng) for _ in range(20)]
    # 64 draws from 4 candidates hold every candidate (with overwhelming probability): always goal 2 (value -2).
    assert all(c.exploration and np.array_equal(c.goal, goals[2]) for c in chosen)


def test_omega_keeps_the_task_goal_at_alpha_one_and_mega_without_a_critic_keeps_it_too() -> None:
    goals = np.array([[0.1, 0.0, 0.0]], np.float32)
    task_goal = np.array([0.05, 0.0, 0.0], np.float32)
    state = CurriculumState(1, 0.0, 0.0, GoalCandidates(goals, np.zeros(1, np.float32), -3.0, 1.0))
    omega = RarestReachableGoals(candidates=4, mix_desired_goal=True)
    choice = omega.choose(
        EpisodeStart(np.zeros(25, np.float32), task_goal, state, TableValuedPolicy(np.zeros(3))),
        np.random.default_rng(1),
    )
    assert not choice.exploration and np.array_equal(choice.goal, task_goal)

    class NoCritic(TableValuedPolicy):
        has_value = False

    mega = RarestReachableGoals(candidates=4, mix_desired_goal=False)
    start = EpisodeStart(np.zeros(25, np.float32), task_goal, state, NoCritic(np.zeros(3)))
    choice = mega.choose(start, np.random.default_rng(1))
    assert not choice.exploration and choice.goal is task_goal


def test_hgg_plays_the_matched_task_placed_in_the_env() -> None:
    env = make_env("FetchPush-v4")
    start = np.array([1.25, 0.70, 0.42], np.float32)
    desired = np.array([1.40, 0.85, 0.42], np.float32)
    target = np.array([1.30, 0.80, 0.42], np.float32)
    state = CurriculumState(1, 1.0, 0.0, MatchedTasks(start[None], desired[None], target[None]))

    class StandStill:
        version = 3

        def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
            return np.zeros(4, np.float32)

    episode = run_episode(
        env,
        StandStill(),
        np.random.default_rng(0),
        ExplorationNoise(0.0, 0.0),
        state,
        MatchedTaskGoals(noise=0.05),
        reset_seed=0,
    )
    env.close()
    np.testing.assert_allclose(episode.achieved_goal[0][:2], start[:2], atol=1e-5)  # the object was placed
    np.testing.assert_array_equal(episode.desired_goal, desired)  # the task's own goal is the matched task's
    assert episode.exploration and not np.array_equal(episode.goal, target)  # the matched goal, with noise on x, y
    assert episode.goal[2] == target[2] and np.abs(episode.goal[:2] - target[:2]).max() < 0.3


def test_place_task_refuses_a_task_without_an_object() -> None:
    env = make_env("FetchReach-v4")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no object"):
        place_task(env, np.zeros(3, np.float32), np.zeros(3, np.float32))
    env.close()


# --- the critic in the policy message ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reward_fn():
    return make_reward_function("FetchPush-v4")


def test_strategies_that_value_goals_receive_the_critic_and_its_value_is_the_learners(reward_fn) -> None:
    config = config_of(Strategy.MEGA).resolved()
    learner = Learner(config, reward_fn)
    rng = np.random.default_rng(2)
    for _ in range(3):
        learner.add_episode(push_episode(rng))
    learner.update_many(3)
    snapshot = learner.snapshot()
    actor, critic = weight_templates(PUSH, config.ddpg, with_critic=True)
    received = decode_policy(encode_policy(snapshot), PUSH, actor, critic)
    policy = Policy.from_snapshot(received, PUSH, config.ddpg)
    observations = rng.normal(0.5, 1.0, (5, PUSH.observation_dim)).astype(np.float32)
    goals = push_episode(rng).achieved_goal[:5]
    ddpg = learner.ddpg
    with torch.no_grad():
        o = ddpg.observation_normalizer.normalize_tensor(torch.from_numpy(observations))
        g = ddpg.goal_normalizer.normalize_tensor(torch.from_numpy(goals))
        expected = ddpg.critic(o, g, ddpg.actor(o, g)).numpy()
    np.testing.assert_allclose(policy.value(observations, goals), expected, rtol=1e-5, atol=1e-6)
    # A receiver that does not value goals refuses a message with a critic, and a HER learner sends none.
    with pytest.raises(WeightMismatchError, match="critic_weights"):
        decode_policy(encode_policy(snapshot), PUSH, actor)
    her = Learner(config_of(Strategy.HER).resolved(), reward_fn)
    assert her.snapshot().critic_weights == {}
    assert not Policy.from_snapshot(her.snapshot(), PUSH, config.ddpg).has_value


# --- replay: CHER's selection and MEP's priorities ---------------------------------------------------------------


def test_cher_batches_are_selected_from_twice_as_many_candidates_and_count_only_what_they_keep(reward_fn) -> None:
    config = config_of(Strategy.CHER, cher=CherConfig(candidates_per_group=32, picks_per_group=16)).resolved()
    learner = Learner(config, reward_fn)
    rng = np.random.default_rng(3)
    for _ in range(4):
        learner.add_episode(push_episode(rng))
    batches = learner.sample_batches(3)
    assert [len(b) for b in batches] == [64, 64, 64]  # batch_size, however many candidates were looked at
    assert learner.batches_sampled == 3
    learner.update_many(2)
    assert learner.samples_drawn == 2 * 64 and learner.batches_sampled == 5  # lambda's schedule follows them
    resumed = Learner(config, reward_fn)
    resumed.load_state_dict(learner.state_dict())
    assert resumed.batches_sampled == 5


def test_an_evaluation_does_not_restart_chers_lambda() -> None:
    """The authors' lambda restarts every 2,000 batches (their epoch); tests every 20,000 env steps must not make it
    restart every 500 updates, as it did when an evaluation closed CHER's epoch."""
    from dcrl.services.learner.loop import TrainingLoop

    loop = TrainingLoop(config_of(Strategy.CHER).resolved(), None)
    try:
        rng = np.random.default_rng(4)
        for _ in range(4):
            loop.insert(push_episode(rng), 0)
        loop.train(3)
        loop.close_epoch(0.0)
        assert loop.learner.batches_sampled == 3
    finally:
        loop.close()


def test_cher_needs_a_batch_of_whole_groups() -> None:
    bad = config_of(Strategy.CHER, cher=CherConfig(picks_per_group=48))
    with pytest.raises(ConfigError, match="multiple of cher.picks_per_group"):
        bad.validate()


def test_hgg_needs_a_task_with_an_object() -> None:
    with pytest.raises(ConfigError, match="no object"):
        dataclasses.replace(config_of(Strategy.HGG), env_id="FetchReach-v4").validate()


def test_mep_never_replays_the_most_common_trajectory(reward_fn) -> None:
    config = config_of(Strategy.MEP).resolved()
    learner = Learner(config, reward_fn)
    rng = np.random.default_rng(4)
    # Nine episodes of a block that barely moves, one that moves far: the curriculum's mixture over the ten.
    episodes = [push_episode(rng, moved=0.0) for _ in range(9)] + [push_episode(rng, moved=0.3)]
    strategy = make_goal_strategy(
        dataclasses.replace(config, mep=dataclasses.replace(config.mep, refit_every_episodes=10, components=2))
    )
    for episode in episodes:
        learner.add_episode(episode)
        strategy.observe_episode(episode)
    state = strategy.state()
    assert isinstance(state.payload, TrajectoryDensity) and len(state.payload.weights) == 2
    learner.use_curriculum(decode_curriculum(encode_curriculum(state), PUSH))
    probability = learner.priorities.probabilities(10)
    assert probability.min() == 0.0 and np.isclose(probability.sum(), 1.0)
    never = np.flatnonzero(probability == 0.0)
    chunk = learner._sample_chunk(20)
    sampled_rows = {tuple(row) for row in chunk.observation}
    for episode_index in never:
        assert not any(tuple(row) in sampled_rows for row in episodes[episode_index].observation[:-1])


# --- every strategy's curriculum, serially and on the wire -------------------------------------------------------


@pytest.mark.parametrize("strategy", list(Strategy))
def test_every_strategy_publishes_its_payload_and_it_survives_the_wire(strategy: Strategy) -> None:
    config = config_of(strategy)
    config = dataclasses.replace(
        config,
        hgg=dataclasses.replace(config.hgg, tasks_per_match=2, distance_resets=20, pool_size=10),
        mep=dataclasses.replace(config.mep, refit_every_episodes=6, trajectories=10),
        mega=dataclasses.replace(config.mega, published_candidates=50),
    ).resolved()
    curriculum = make_goal_strategy(config)
    rng = np.random.default_rng(5)
    if strategy is Strategy.HGG:
        learner = Learner(config, make_reward_function("FetchPush-v4"))
        learner.add_episode(push_episode(rng))
        curriculum.observe_policy(Policy.from_snapshot(learner.snapshot(), PUSH, config.ddpg))
    for _ in range(12):  # DCRL fits once both buffers hold 10 goals
        curriculum.observe_episode(push_episode(rng))
    curriculum.observe_test_success(0.5, 10)
    state = curriculum.state()
    payload_type = {
        Strategy.HER: type(None),
        Strategy.CHER: type(None),
        Strategy.DCRL: DensityGoals,
        Strategy.MEGA: GoalCandidates,
        Strategy.OMEGA: GoalCandidates,
        Strategy.HGG: MatchedTasks,
        Strategy.MEP: TrajectoryDensity,
    }[strategy]
    assert type(state.payload) is payload_type
    assert (strategy_parts(strategy).payload or type(None)) is payload_type  # the strategy table says so too
    received = decode_curriculum(encode_curriculum(state), PUSH)
    assert type(received.payload) is payload_type and received.version == state.version
    if strategy in (Strategy.MEGA, Strategy.OMEGA, Strategy.HGG, Strategy.DCRL, Strategy.MEP):
        assert state.version >= 1
    # A resumed curriculum publishes the same state.
    again = make_goal_strategy(config)
    again.load_state_dict(curriculum.state_dict())
    assert again.state().version == state.version


def test_mep_keeps_its_last_mixture_when_the_fit_fails(monkeypatch) -> None:
    """scikit-learn raises when a component's covariance is ill-defined (degenerate trajectories); the run goes on."""
    from dcrl.services.curriculum import other_strategies

    def failing_fit(features: np.ndarray, n_components: int, *, seed: int) -> None:
        raise np.linalg.LinAlgError("5-th leading minor of the array is not positive definite")

    config = config_of(Strategy.MEP)
    config = dataclasses.replace(config, mep=dataclasses.replace(config.mep, refit_every_episodes=6, trajectories=10))
    curriculum = make_goal_strategy(config.resolved())
    monkeypatch.setattr(other_strategies, "fit_trajectory_mixture", failing_fit)
    rng = np.random.default_rng(5)
    for _ in range(12):
        curriculum.observe_episode(push_episode(rng))
    assert curriculum.fit_failures == 2
    state = curriculum.state()
    assert state.version == 0 and len(state.payload.weights) == 0  # nothing fitted: the learner stays uniform
