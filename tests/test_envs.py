"""The task factory: every Fetch task by id, its goal-space description and its batched reward."""

import numpy as np
import pytest

from dcrl.core.envs import make_env, make_reward_function, task_spec

GYMNASIUM_ROBOTICS_TASKS = ["FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4"]


@pytest.mark.parametrize("env_id", GYMNASIUM_ROBOTICS_TASKS)
def test_spec_matches_the_env(env_id):
    spec = task_spec(env_id)
    env = make_env(env_id)
    observation, _ = env.reset(seed=0)
    assert observation["observation"].shape == (spec.observation_dim,)
    assert observation["desired_goal"].shape == (spec.goal_dim,)
    assert env.action_space.shape == (spec.action_dim,)
    assert env.spec.max_episode_steps == spec.max_episode_steps
    assert env.unwrapped.distance_threshold == spec.distance_threshold
    assert np.all(np.asarray(spec.goal_low) < observation["desired_goal"])
    assert np.all(observation["desired_goal"] < np.asarray(spec.goal_high))
    env.close()


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "FetchReach-v4"])
def test_batched_reward_agrees_with_is_success(env_id):
    env = make_env(env_id)
    reward = make_reward_function(env_id)
    observation, _ = env.reset(seed=1)
    achieved, desired, success = [], [], []
    rng = np.random.default_rng(0)
    for _ in range(60):
        observation, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4))
        achieved.append(observation["achieved_goal"])
        # Goals near and far from the achieved one, so both rewards occur.
        desired.append(observation["achieved_goal"] + rng.normal(0, 0.04, 3))
        success.append(np.linalg.norm(achieved[-1] - desired[-1]) < env.unwrapped.distance_threshold)
        if terminated or truncated:
            env.reset()
    rewards = reward(np.asarray(achieved), np.asarray(desired))
    assert rewards.shape == (60,) and rewards.dtype == np.float32
    assert set(np.unique(rewards)) == {-1.0, 0.0}
    np.testing.assert_array_equal(rewards == 0.0, np.asarray(success))


def test_reward_matches_the_env_on_its_own_step():
    env = make_env("FetchPush-v4")
    reward = make_reward_function("FetchPush-v4")
    observation, _ = env.reset(seed=2)
    observation, env_reward, *_ = env.step(np.zeros(4))
    ours = reward(observation["achieved_goal"][None], observation["desired_goal"][None])[0]
    assert ours == env_reward
