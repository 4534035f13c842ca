"""Normalizer, DDPG, Learner, the actors' Policy and the samples-per-insert rate limiter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dcrl.core.agent import Policy, RunningNormalizer
from dcrl.core.agent.policy import weight_templates
from dcrl.core.config import DDPGConfig, ReplayConfig, RunConfig, Strategy
from dcrl.core.data import Episode
from dcrl.core.device import Precision
from dcrl.core.envs import make_reward_function, task_spec
from dcrl.core.strategy_config import CherConfig
from dcrl.protocol import InvalidArrayError, decode_policy, encode_policy
from dcrl.services.learner import (
    DDPG,
    Learner,
    SamplesPerInsertLimiter,
    TransitionBatch,
)

from .harness import single_worker

torch.set_num_threads(1)

PUSH = task_spec("FetchPush-v4")
SMALL_NETS = DDPGConfig(hidden_size=64, batch_size=32, precision=Precision.FP32)  # equations checked to 1e-5


@pytest.fixture(scope="module")
def reward_fn():
    return make_reward_function("FetchPush-v4")


def random_episode(rng: np.random.Generator, steps: int = 50) -> Episode:
    """FetchPush-shaped episode with plausible scales: observations ~ N(0.5, 1), goals on a table-sized patch."""
    observation = rng.normal(0.5, 1.0, (steps + 1, PUSH.observation_dim)).astype(np.float32)
    achieved_goal = (np.array([1.3, 0.75, 0.42]) + rng.uniform(-0.15, 0.15, (steps + 1, 3))).astype(np.float32)
    goal = (np.array([1.3, 0.75, 0.42]) + rng.uniform(-0.15, 0.15, 3)).astype(np.float32)
    return Episode(
        observation=observation,
        achieved_goal=achieved_goal,
        action=rng.uniform(-1, 1, (steps, PUSH.action_dim)).astype(np.float32),
        goal=goal,
        desired_goal=goal.copy(),
        success=False,
        exploration=False,
        policy_version=0,
    )


def random_batch(rng: np.random.Generator, size: int = 64) -> TransitionBatch:
    return TransitionBatch(
        observation=rng.normal(0, 1, (size, PUSH.observation_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (size, PUSH.action_dim)).astype(np.float32),
        reward=-(rng.random(size) < 0.7).astype(np.float32),
        next_observation=rng.normal(0, 1, (size, PUSH.observation_dim)).astype(np.float32),
        goal=rng.normal(0, 1, (size, PUSH.goal_dim)).astype(np.float32),
    )


def small_config(seed: int = 0, **curriculum: object) -> RunConfig:
    return dataclasses.replace(
        single_worker(seed=seed, replay={"capacity": 50 * 20}, curriculum={"augmented_transitions": 16, **curriculum}),
        ddpg=SMALL_NETS,
    )


def filled_learner(config: RunConfig, reward_fn, episodes: int = 6) -> Learner:
    learner = Learner(config, reward_fn)
    rng = np.random.default_rng(123)
    for _ in range(episodes):
        learner.add_episode(random_episode(rng))
    learner.set_augmentation_goals(random_episode(rng).achieved_goal[:20])
    return learner


def same_tensors(first: dict, second: dict) -> bool:
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


# ---- normalizer


def test_normalizer_agrees_with_numpy_including_clipping():
    rng = np.random.default_rng(0)
    normalizer = RunningNormalizer(dim=6, eps=0.01, clip_raw=200.0, clip=5.0)
    # The last dimension is narrow, so large inputs normalize beyond +-5 there and must be clipped.
    chunks = [rng.normal(3.0, [80.0, 80.0, 80.0, 80.0, 80.0, 1.0], (n, 6)) for n in (1, 17, 300)]
    chunks[1][:, 0] = 1e4  # raw values beyond +-200 are clipped before they enter the statistics
    for chunk in chunks:
        normalizer.update(chunk)

    data = np.clip(np.concatenate(chunks), -200.0, 200.0)
    assert normalizer.count == len(data)
    np.testing.assert_allclose(normalizer.mean, data.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(normalizer.std, data.std(axis=0), rtol=1e-5)
    # A constant dimension has variance 0 (or a rounding error below it): its std is floored at eps.
    constant = RunningNormalizer(dim=2, eps=0.01)
    constant.update(np.full((10, 2), 0.25))
    np.testing.assert_array_equal(constant.std, np.float32(0.01))

    x = rng.normal(0.0, 400.0, (50, 6)).astype(np.float32)
    expected = np.clip((np.clip(x, -200, 200) - normalizer.mean) / normalizer.std, -5, 5)
    normalized = normalizer.normalize(x)
    np.testing.assert_allclose(normalized, expected, rtol=1e-6)
    assert normalized.dtype == np.float32 and np.abs(normalized).max() == 5.0  # output clipping happened
    # The torch path the learner trains with gives the numpy path's values bit for bit.
    np.testing.assert_array_equal(normalizer.normalize_tensor(torch.from_numpy(x)).numpy(), normalized)
    stats = normalizer.stats()
    assert stats.mean.dtype == stats.std.dtype == np.float32


def test_normalizer_refuses_wrong_shapes():
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        RunningNormalizer(dim=4).update(np.zeros((3, 5)))


def test_normalizer_state_round_trip_and_fresh_defaults():
    fresh = RunningNormalizer(dim=3)
    np.testing.assert_array_equal(fresh.normalize(np.array([1.0, -300.0, 7.0])), [1.0, -5.0, 5.0])
    normalizer = RunningNormalizer(dim=3)
    normalizer.update(np.random.default_rng(1).normal(size=(40, 3)))
    fresh.load_state_dict(normalizer.state_dict())
    np.testing.assert_array_equal(fresh.mean, normalizer.mean)
    np.testing.assert_array_equal(fresh.std, normalizer.std)
    with pytest.raises(ValueError, match="eps, clip_raw"):
        RunningNormalizer(dim=3, clip=3.0).load_state_dict(normalizer.state_dict())


# ---- DDPG


def test_critic_target_is_clipped_to_the_return_range():
    """Force Q' to a constant through the target critic's last layer; the loss then shows the target used."""
    batch = random_batch(np.random.default_rng(0))
    gamma = SMALL_NETS.gamma
    for constant, expected_target in (
        (100.0, np.zeros(64)),  # r + gamma * 100 > 0: clipped to 0
        (-1000.0, np.full(64, -1.0 / (1.0 - gamma))),  # below -1 / (1 - gamma) = -50: clipped there
        (-10.0, batch.reward + gamma * -10.0),  # inside the range: untouched
    ):
        fresh = DDPG(PUSH, SMALL_NETS, seed=0)
        last_layer = fresh.target_critic.net[-1]
        with torch.no_grad():
            last_layer.weight.zero_()
            last_layer.bias.fill_(constant)
            o = fresh.observation_normalizer.normalize_tensor(torch.from_numpy(batch.observation))
            g = fresh.goal_normalizer.normalize_tensor(torch.from_numpy(batch.goal))
            q = fresh.critic(o, g, torch.from_numpy(batch.action)).numpy().astype(np.float64)
        metrics = fresh.update(batch)
        assert metrics.critic_loss == pytest.approx(np.mean((q - expected_target) ** 2), rel=1e-5)
        assert metrics.mean_q == pytest.approx(q.mean(), rel=1e-5, abs=1e-6)
        assert fresh.clip_return == pytest.approx(50.0)


def test_target_networks_move_by_polyak_once_per_interval():
    ddpg = DDPG(PUSH, dataclasses.replace(SMALL_NETS, target_update_interval=3), seed=0)
    before = [p.clone() for p in ddpg.target_actor.parameters()]
    rng = np.random.default_rng(5)
    for _ in range(2):
        ddpg.update(random_batch(rng))
    assert all(torch.equal(a, b) for a, b in zip(before, ddpg.target_actor.parameters(), strict=True))
    ddpg.update(random_batch(rng))
    online = list(ddpg.actor.parameters())
    for old, new, current in zip(before, ddpg.target_actor.parameters(), online, strict=True):
        torch.testing.assert_close(new, 0.95 * old + 0.05 * current)


def test_same_seed_gives_identical_weights_after_ten_updates():
    batches = [random_batch(np.random.default_rng(i)) for i in range(10)]
    runs = []
    for seed in (7, 7, 8):
        ddpg = DDPG(PUSH, dataclasses.replace(SMALL_NETS, target_update_interval=4), seed=seed)
        for batch in batches:
            ddpg.update(batch)
        runs.append(ddpg)
    for name in ("actor", "critic", "target_actor", "target_critic"):
        assert same_tensors(getattr(runs[0], name).state_dict(), getattr(runs[1], name).state_dict())
    assert not same_tensors(runs[0].actor.state_dict(), runs[2].actor.state_dict())


def test_float64_batches_are_refused():
    batch = dataclasses.replace(random_batch(np.random.default_rng(0)), reward=np.zeros(64))
    with pytest.raises(TypeError, match="reward is float64"):
        DDPG(PUSH, SMALL_NETS, seed=0).update(batch)


def test_normalizers_learn_from_her_relabeled_transitions_of_each_episode():
    ddpg = DDPG(PUSH, SMALL_NETS, seed=0, relabel_probability=1.0)
    episode = random_episode(np.random.default_rng(0))
    ddpg.update_normalizers(episode)
    assert ddpg.observation_normalizer.count == ddpg.goal_normalizer.count == 50
    # With p = 1 every goal is an achieved goal of rows 1..T, never the pursued goal: the mean lies among them.
    achieved = episode.achieved_goal[1:].astype(np.float64)
    assert (ddpg.goal_normalizer.mean >= achieved.min(axis=0) - 1e-6).all()
    assert (ddpg.goal_normalizer.mean <= achieved.max(axis=0) + 1e-6).all()


# ---- Learner


def test_learner_is_deterministic_for_a_seed(reward_fn):
    weights = []
    for seed in (3, 3, 4):
        learner = filled_learner(small_config(seed), reward_fn)
        for _ in range(10):
            learner.update()
        weights.append(learner.ddpg.actor.state_dict())
    assert same_tensors(weights[0], weights[1])
    assert not same_tensors(weights[0], weights[2])
    # update_many draws its batches together; it is just as reproducible.
    twins = [filled_learner(small_config(3), reward_fn) for _ in range(2)]
    first, second = (learner.update_many(10) for learner in twins)
    assert first == second and first.updates == 10
    assert same_tensors(twins[0].ddpg.critic.state_dict(), twins[1].ddpg.critic.state_dict())
    assert twins[0].updates == 10 and twins[0].samples_drawn == 10 * 32


def test_update_many_is_the_steps_of_its_batches_with_their_mean_metrics(reward_fn):
    """update_many(n) trains on exactly the batches sample_batches(n) would draw, and averages their metrics."""
    bulk, stepped = (filled_learner(small_config(), reward_fn) for _ in range(2))
    metrics = bulk.update_many(5)
    singles = [stepped.ddpg.update(batch) for batch in stepped.sample_batches(5)]
    assert metrics.updates == 5 and bulk.updates == stepped.updates == 5
    for name in ("critic_loss", "actor_loss", "mean_q"):
        assert getattr(metrics, name) == pytest.approx(np.mean([getattr(m, name) for m in singles]), rel=1e-6)
    for name in ("actor", "critic", "target_actor", "target_critic"):
        assert same_tensors(getattr(bulk.ddpg, name).state_dict(), getattr(stepped.ddpg, name).state_dict())
    # The generators are where they would be: the next draws agree too.
    np.testing.assert_array_equal(bulk.sample_batch().observation, stepped.sample_batch().observation)
    with pytest.raises(ValueError, match=">= 1"):
        bulk.update_many(0)


def test_large_batches_are_drawn_in_bounded_chunks_of_the_same_stream(reward_fn, monkeypatch):
    """Above MAX_ROWS_PER_DRAW the draws get smaller; the batches are still sample_batches' draws of that size."""
    from dcrl.services.learner import learner as learner_module

    monkeypatch.setattr(learner_module, "MAX_ROWS_PER_DRAW", 2 * (32 + 16))  # two batches per draw
    chunked, stepped = (filled_learner(small_config(), reward_fn) for _ in range(2))
    chunked.update_many(5)
    for draw in (2, 2, 1):
        for batch in stepped.sample_batches(draw):
            stepped.ddpg.update(batch)
    assert same_tensors(chunked.ddpg.actor.state_dict(), stepped.ddpg.actor.state_dict())
    assert chunked.samples_drawn == 5 * 32


def test_learner_counts_and_batch_composition(reward_fn):
    learner = filled_learner(small_config(), reward_fn)
    assert len(learner.sample_batch()) == 32 + 16  # dcrl with transition augmentation: 16 augmented on top
    for _ in range(3):
        learner.update()
    assert learner.updates == 3 and learner.samples_drawn == 3 * 32
    learner.set_augmentation_goals(np.zeros((0, 3), np.float32))
    assert len(learner.sample_batch()) == 32  # no goals from the curriculum yet
    for off in (small_config(strategy=Strategy.HER), small_config(transition_augmentation=False)):
        assert len(filled_learner(off, reward_fn).sample_batch()) == 32
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        learner.set_augmentation_goals(np.zeros((4, 2), np.float32))


@pytest.mark.parametrize("strategy", [Strategy.HER, Strategy.CHER, Strategy.MEP])
def test_the_learner_draws_actual_goals_by_its_replay_setting_and_its_normalizer_follows_the_mix(reward_fn, strategy):
    """replay.actual_goal_fraction reaches the batches the learner trains on, on each of its ways of drawing them
    (uniform, CHER's selection, MEP's priorities): with her_k 4 and fraction 1 no goal is a future achieved goal;
    every goal is a stored episode's pursued goal. Its normalizer then sees future goals in the share training
    gives them (none)."""
    actual = dataclasses.replace(
        small_config(strategy=strategy),
        replay=ReplayConfig(capacity=50 * 20, actual_goal_fraction=1.0),
        cher=CherConfig(picks_per_group=8, candidates_per_group=16),  # whole groups in a batch of 32
    )
    learner = filled_learner(actual, reward_fn)
    stored_goals = learner.buffer.goal[: learner.buffer.episodes_stored]
    goals = np.concatenate([batch.goal for batch in learner.sample_batches(8)])
    assert (goals[:, None, :] == stored_goals[None]).all(axis=2).any(axis=1).all()
    assert len({tuple(goal) for goal in goals}) == len(stored_goals)  # other episodes' too, not only their own
    assert learner.ddpg.relabel_probability == 0.0
    assert filled_learner(small_config(strategy=Strategy.HER), reward_fn).ddpg.relabel_probability == pytest.approx(0.8)


def test_learner_refuses_to_update_without_data(reward_fn):
    with pytest.raises(RuntimeError, match="add episodes"):
        Learner(small_config(), reward_fn).update()


def test_snapshot_policy_acts_exactly_as_the_learner(reward_fn):
    config = dataclasses.replace(small_config(), ddpg=DDPGConfig(batch_size=32))  # the paper's 3 x 256 networks
    learner = filled_learner(config, reward_fn)
    for _ in range(3):
        learner.update()
    first = learner.snapshot()
    snapshot = learner.snapshot()
    assert (first.version, snapshot.version, learner.snapshots_taken) == (1, 2, 2)
    policy = Policy.from_snapshot(snapshot, PUSH, config.ddpg)
    assert policy.version == 2
    rng = np.random.default_rng(9)
    for _ in range(20):
        episode = random_episode(rng, steps=1)
        observation, goal = episode.observation[0] * 50.0, episode.goal  # large values exercise the clipping too
        action = policy.act(observation, goal)
        assert action.shape == (4,) and action.dtype == np.float32
        np.testing.assert_array_equal(action, learner.ddpg.act(observation[None], goal[None])[0])
    with pytest.raises(ValueError, match="one observation"):
        policy.act(np.zeros((2, 25), np.float32), np.zeros(3, np.float32))


def test_a_snapshot_of_another_task_is_refused_where_it_comes_in():
    """Over the wire, by the sizes of its statistics (before its weights are looked at); in one process, where the
    learner's own DDPG takes every snapshot, by torch's strict load of weights that do not fit."""
    reach = task_spec("FetchReach-v4")  # 10-dim observations
    snapshot = DDPG(reach, SMALL_NETS, seed=0).snapshot(1)
    template, _ = weight_templates(PUSH, SMALL_NETS, with_critic=False)
    with pytest.raises(InvalidArrayError, match=r"mean has shape \(10,\); FetchPush-v4 needs \(25,\).*another task"):
        decode_policy(encode_policy(snapshot), PUSH, template)
    with pytest.raises(ValueError, match="learner's task"):
        Policy.from_snapshot(snapshot, PUSH, SMALL_NETS)
    with pytest.raises(ValueError, match="hidden_size"):
        Policy.from_snapshot(DDPG(PUSH, SMALL_NETS, seed=0).snapshot(1), PUSH, DDPGConfig(hidden_size=32))


def test_snapshot_weights_are_a_copy(reward_fn):
    learner = filled_learner(small_config(), reward_fn)
    snapshot = learner.snapshot()
    kept = {k: v.copy() for k, v in snapshot.actor_weights.items()}
    learner.update()
    assert all(np.array_equal(kept[k], snapshot.actor_weights[k]) for k in kept)


def test_save_and_load_resume_identical_updates(reward_fn, tmp_path):
    original = filled_learner(small_config(), reward_fn)
    for _ in range(4):
        original.update()
    original.snapshot()
    original.save(tmp_path / "learner.pt")
    original.save(tmp_path / "no-replay.pt", include_replay=False)
    expected = [original.update() for _ in range(2)] + [original.update_many(3)]

    resumed = Learner(small_config(), reward_fn)
    resumed.load(tmp_path / "learner.pt")
    assert (resumed.updates, resumed.samples_drawn, resumed.snapshots_taken) == (4, 4 * 32, 1)
    assert [resumed.update() for _ in range(2)] + [resumed.update_many(3)] == expected
    for name in ("actor", "critic", "target_actor", "target_critic"):
        assert same_tensors(getattr(resumed.ddpg, name).state_dict(), getattr(original.ddpg, name).state_dict())

    without_replay = Learner(small_config(), reward_fn)
    without_replay.load(tmp_path / "no-replay.pt")
    assert len(without_replay.buffer) == 0 and without_replay.updates == 4
    assert (tmp_path / "no-replay.pt").stat().st_size < (tmp_path / "learner.pt").stat().st_size

    other = Learner(dataclasses.replace(small_config(), ddpg=DDPGConfig(hidden_size=32)), reward_fn)
    with pytest.raises(ValueError, match="saved with ddpg"):
        other.load(tmp_path / "learner.pt")


# ---- rate limiter


def test_rate_limiter_follows_reverb_sample_to_insert_ratio():
    limiter = SamplesPerInsertLimiter(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=4.0)
    # Stage 1: inserts up to the minimum size are free, sampling is blocked.
    assert limiter.can_insert(10) and not limiter.can_sample(1)
    limiter.insert(9)
    assert not limiter.can_sample(1)
    limiter.insert(1)
    # Stage 2: diff = inserts * 2 - samples must stay within [20 - 4, 20 + 4].
    assert limiter.can_sample(4) and not limiter.can_sample(5)
    assert limiter.can_insert(2) and not limiter.can_insert(3)
    limiter.sample(4)
    assert not limiter.can_sample(1)  # sampled ahead of the ratio by the whole error buffer
    assert limiter.can_insert(4) and not limiter.can_insert(5)
    limiter.insert(4)
    assert limiter.error == pytest.approx(4.0) and limiter.can_sample(8) and not limiter.can_sample(9)

    with pytest.raises(ValueError, match="error_buffer"):
        SamplesPerInsertLimiter(samples_per_insert=8.0, min_size_to_sample=1, error_buffer=7.0)
    with pytest.raises(ValueError, match=">= 1"):
        limiter.sample(0)


def test_updates_owed_holds_the_ratio_in_serial_mode():
    limiter = SamplesPerInsertLimiter(samples_per_insert=102.4, min_size_to_sample=100, error_buffer=2688.0)
    owed = []
    for _ in range(40):  # 40 episodes of 50 steps, then the updates owed
        limiter.insert(50)
        updates = limiter.updates_owed(256)
        assert updates == 0 or limiter.can_sample(updates * 256)
        for _ in range(updates):
            limiter.sample(256)
        owed.append(updates)
        assert limiter.inserts < 100 or 0 <= limiter.error < 256
    assert owed[:4] == [0, 0, 20, 20]  # warm-up inserts (the first 100) are owed nothing; 50 x 102.4 = 20 x 256
    assert limiter.samples == (limiter.inserts - 100) * 102.4

    restored = SamplesPerInsertLimiter(samples_per_insert=102.4, min_size_to_sample=100, error_buffer=2688.0)
    restored.load_state_dict(limiter.state_dict())
    assert (restored.inserts, restored.samples) == (limiter.inserts, limiter.samples)


# ---- CUDA (skipped where torch sees no GPU; every other test runs on the CPU)

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU here (torch.cuda.is_available())")


def parameter_vector(learner: Learner) -> torch.Tensor:
    modules = (learner.ddpg.actor, learner.ddpg.critic)
    return torch.cat([p.detach().cpu().reshape(-1) for m in modules for p in m.parameters()])


@needs_cuda
def test_a_cuda_learner_trains_as_the_cpu_learner(reward_fn):
    cpu, cuda = (filled_learner(dataclasses.replace(small_config(), device=d), reward_fn) for d in ("cpu", "cuda"))
    assert all(p.is_cuda for p in cuda.ddpg.critic.parameters())
    initial = parameter_vector(cpu)
    assert torch.equal(parameter_vector(cuda), initial)  # initialized on the CPU from the seed, then moved
    first = [learner.update() for learner in (cpu, cuda)]
    for name in ("critic_loss", "actor_loss", "mean_q"):  # same weights, batches and statistics: same losses
        assert getattr(first[1], name) == pytest.approx(getattr(first[0], name), rel=1e-4, abs=1e-6)
    later = [learner.update_many(6) for learner in (cpu, cuda)]
    assert later[1].critic_loss == pytest.approx(later[0].critic_loss, rel=1e-3, abs=1e-5)
    # Adam's first steps are nearly sign(gradient), so a gradient that rounding tips across zero moves one weight
    # the other way: compare the whole movement, which such single weights hardly change.
    moved = parameter_vector(cpu) - initial
    gap = torch.linalg.vector_norm(parameter_vector(cuda) - parameter_vector(cpu))
    assert gap < 2e-2 * torch.linalg.vector_norm(moved)
    snapshot = cuda.snapshot()
    assert all(isinstance(w, np.ndarray) for w in snapshot.actor_weights.values())
    observation, goal = random_episode(np.random.default_rng(4)).observation, np.zeros((51, 3), np.float32)
    np.testing.assert_allclose(cuda.ddpg.act(observation, goal), cpu.ddpg.act(observation, goal), atol=2e-2)


@needs_cuda
def test_a_checkpoint_moves_between_cuda_and_cpu(reward_fn, tmp_path):
    cuda_config = dataclasses.replace(small_config(), device="cuda")
    cuda = filled_learner(cuda_config, reward_fn)
    cuda.update_many(3)
    cuda.save(tmp_path / "cuda.pt")
    state = torch.load(tmp_path / "cuda.pt", weights_only=True)  # no map_location: every tensor was saved on the host
    tensors = [v for v in state["ddpg"]["actor_optimizer"]["state"][0].values()] + list(state["ddpg"]["actor"].values())
    assert tensors and all(t.device.type == "cpu" for t in tensors)

    cpu = Learner(small_config(), reward_fn)
    cpu.load(tmp_path / "cuda.pt")
    assert torch.equal(parameter_vector(cpu), parameter_vector(cuda)) and cpu.updates == 3
    cpu.update_many(2)
    cpu.save(tmp_path / "cpu.pt")
    back = Learner(cuda_config, reward_fn)
    back.load(tmp_path / "cpu.pt")
    assert torch.equal(parameter_vector(back), parameter_vector(cpu))
    optimizer_state = back.ddpg.critic_optimizer.state[next(back.ddpg.critic.parameters())]
    assert optimizer_state["exp_avg"].is_cuda  # the optimizer went to the device with its parameters
    expected = cpu.update_many(2)
    assert back.update_many(2).critic_loss == pytest.approx(expected.critic_loss, rel=1e-3, abs=1e-5)
