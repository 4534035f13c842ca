"""The paper's four new tasks (dcrl.core.envs.paper) against their specification in docs/tasks.md.

The numbers below are docs/tasks.md's, written out again on purpose: the tests check the envs against the spec, not
against the constants the envs were built from.
"""

from __future__ import annotations

import ctypes.util
import importlib
import os
import pickle
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from PIL import Image

import dcrl.core.envs
import dcrl.core.envs.paper as paper
from dcrl.core.envs.render import image_name, write_png

from .harness import ProcessOwner

PAPER_TASK_IDS = (
    "dcrl/FetchPushObstacle-v0",
    "dcrl/FetchPnPInAir-v0",
    "dcrl/FetchPnPObstacle-v0",
    "dcrl/FetchThrowBall-v0",
)
BLOCK_HALF_SIZE = 0.025
BALL_RADIUS = 0.03
TABLE_TOP = 0.4
THRESHOLD = 0.05


def make(env_id: str) -> gym.Env:
    """The bare env (no wrappers), for reaching into its simulation."""
    return gym.make(env_id).unwrapped


def reset_many(env: gym.Env, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts[count, 3], goals[count, 3]): the achieved and desired goal after each of `count` seeded resets."""
    env.reset(seed=12345)
    starts, goals = [], []
    for _ in range(count):
        observation, _ = env.reset()
        starts.append(observation["achieved_goal"])
        goals.append(observation["desired_goal"])
    return np.array(starts), np.array(goals)


def assert_spans(values: np.ndarray, low: float, high: float, name: str, coverage: float = 0.9) -> None:
    """Every value inside [low, high], and the samples cover most of it (the distribution is not narrower)."""
    tolerance = 1e-6
    assert values.min() >= low - tolerance, f"{name}: {values.min():.4f} below {low}"
    assert values.max() <= high + tolerance, f"{name}: {values.max():.4f} above {high}"
    assert values.max() - values.min() >= coverage * (high - low), f"{name}: samples cover too little of the range"


def footprint_overlaps(obstacles: tuple[paper.Box, ...], centers: np.ndarray, half_size: float) -> np.ndarray:
    """Per centre: does a cube of `half_size` around it intersect any obstacle?"""
    return np.array([any(box.overlaps(center, np.full(3, half_size)) for box in obstacles) for center in centers])


# --- registration and specs -------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", PAPER_TASK_IDS)
def test_task_spec_matches_the_env(env_id: str) -> None:
    spec = dcrl.core.envs.task_spec(env_id)
    env = dcrl.core.envs.make_env(env_id)
    assert spec.env_id == env_id
    assert spec.observation_dim == env.observation_space["observation"].shape[0] == 25
    assert spec.goal_dim == env.observation_space["desired_goal"].shape[0] == 3
    assert spec.goal_dim == env.observation_space["achieved_goal"].shape[0]
    assert spec.action_dim == env.action_space.shape[0] == 4
    assert spec.max_episode_steps == env.spec.max_episode_steps == 50
    assert spec.distance_threshold == env.unwrapped.distance_threshold == THRESHOLD
    assert spec.table_top == (env_id in ("dcrl/FetchPushObstacle-v0", "dcrl/FetchThrowBall-v0"))
    assert spec.default_alpha == 0.5
    assert spec.source == "dcrl (paper Section V.A)"
    assert spec.description
    env.close()


def run_fresh(processes: ProcessOwner, script: str) -> str:
    """Run `script` in a fresh interpreter (nothing of dcrl imported yet); returns its stdout."""
    result = processes.run([sys.executable, "-c", script], timeout=300)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def test_gymnasium_module_syntax_needs_nothing_imported_first(processes: ProcessOwner) -> None:
    # gymnasium's "module:id" syntax imports dcrl.core.envs.paper, which registers every id: any gymnasium client works.
    script = (
        "import gymnasium\n"
        "for name in ('FetchPushObstacle', 'FetchPnPInAir', 'FetchPnPObstacle', 'FetchThrowBall'):\n"
        "    env = gymnasium.make(f'dcrl.core.envs.paper:dcrl/{name}-v0')\n"
        "    observation, _ = env.reset(seed=0)\n"
        "    assert observation['observation'].shape == (25,)\n"
        "    assert env.spec.max_episode_steps == 50\n"
        "print('ok')\n"
    )
    assert run_fresh(processes, script) == "ok"


def test_the_factory_finds_the_ids_without_importing_paper_itself(processes: ProcessOwner) -> None:
    # The specs are plain data in dcrl.core.envs.tasks; make_env imports dcrl.core.envs.paper, which registers every
    # dcrl/ id.
    script = (
        "import gymnasium\n"
        "import dcrl.core.envs\n"
        f"for env_id in {PAPER_TASK_IDS!r}:\n"
        "    assert dcrl.core.envs.task_spec(env_id).env_id == env_id\n"
        "    dcrl.core.envs.make_env(env_id).close()\n"
        "    gymnasium.make(env_id).close()\n"
        "print('ok')\n"
    )
    assert run_fresh(processes, script) == "ok"


def test_every_paper_task_has_a_spec_and_an_env_class() -> None:
    paper_specs = {env_id for env_id, spec in dcrl.core.envs.TASKS.items() if spec.source == "dcrl (paper Section V.A)"}
    assert paper_specs == set(paper.ENV_CLASSES) == set(PAPER_TASK_IDS)


def test_reimport_does_not_register_again() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is registered over
        importlib.reload(paper)
    for env_id in PAPER_TASK_IDS:
        assert gym.spec(env_id).entry_point == f"dcrl.core.envs.paper:{type(make(env_id)).__name__}"


@pytest.mark.parametrize("env_id", PAPER_TASK_IDS)
def test_gymnasium_check_env_passes(env_id: str) -> None:
    with warnings.catch_warnings():
        # Fetch observation boxes are unbounded, as in gymnasium-robotics; check_env warns about that only.
        warnings.filterwarnings("ignore", message=".*observation space (minimum|maximum) value is.*")
        check_env(make(env_id), skip_render_check=True)


@pytest.mark.parametrize("env_id", PAPER_TASK_IDS)
def test_pickles_into_an_equal_env(env_id: str) -> None:
    env = make(env_id)
    clone = pickle.loads(pickle.dumps(env))
    assert type(clone) is type(env)
    first, _ = env.reset(seed=3)
    second, _ = clone.reset(seed=3)
    np.testing.assert_array_equal(first["observation"], second["observation"])
    np.testing.assert_array_equal(first["desired_goal"], second["desired_goal"])


# --- start and goal distributions ---------------------------------------------------------------------------------


def test_push_obstacle_starts_and_goals() -> None:
    env = make("dcrl/FetchPushObstacle-v0")
    starts, goals = reset_many(env, 2000)
    gripper = env.initial_gripper_xpos
    block_on_table = TABLE_TOP + BLOCK_HALF_SIZE

    # Walls: half-size (0.02, 0.14, 0.05) at (1.25, 0.95, 0.45) and (1.25, 0.55, 0.45): a 12 cm gap at y 0.69-0.81.
    walls = sorted(env.obstacles, key=lambda box: box.center[1])
    np.testing.assert_allclose([box.center for box in walls], [[1.25, 0.55, 0.45], [1.25, 0.95, 0.45]])
    np.testing.assert_allclose([box.half_size for box in walls], [[0.02, 0.14, 0.05]] * 2)
    np.testing.assert_allclose([walls[0].high[1], walls[1].low[1]], [0.69, 0.81])

    # Start: gripper xy + U(-0.15, 0.15)^2, >= 0.1 m from the gripper, beyond the wall by both half-widths.
    assert_spans(starts[:, 0], 1.25 + 0.02 + BLOCK_HALF_SIZE, gripper[0] + 0.15, "start x", coverage=0.8)
    assert_spans(starts[:, 1], gripper[1] - 0.15, gripper[1] + 0.15, "start y")
    assert np.all(np.linalg.norm(starts[:, :2] - gripper[:2], axis=1) >= 0.1)
    np.testing.assert_allclose(starts[:, 2], block_on_table, atol=2e-3)

    # Goal: x ~ U(1.075 + 0.025, 1.25 - 0.02 - 0.025), y ~ U(0.5, 1.0), on the table: all behind the walls.
    assert_spans(goals[:, 0], 1.075 + BLOCK_HALF_SIZE, 1.25 - 0.02 - BLOCK_HALF_SIZE, "goal x")
    assert_spans(goals[:, 1], 0.5, 1.0, "goal y")
    np.testing.assert_allclose(goals[:, 2], env.height_offset)
    np.testing.assert_allclose(goals[:, 2], block_on_table, atol=2e-3)

    assert not footprint_overlaps(env.obstacles, starts, BLOCK_HALF_SIZE).any()
    assert not footprint_overlaps(env.obstacles, goals, BLOCK_HALF_SIZE).any()
    assert np.all(starts[:, 0] > 1.25) and np.all(goals[:, 0] < 1.25)  # opposite sides of the wall line


def test_pnp_in_air_starts_and_goals() -> None:
    env = make("dcrl/FetchPnPInAir-v0")
    starts, goals = reset_many(env, 2000)
    gripper = env.initial_gripper_xpos

    for axis, name in ((0, "x"), (1, "y")):
        assert_spans(starts[:, axis], gripper[axis] - 0.15, gripper[axis] + 0.15, f"start {name}")
        assert_spans(goals[:, axis], gripper[axis] - 0.15, gripper[axis] + 0.15, f"goal {name}")
    assert np.all(np.linalg.norm(starts[:, :2] - gripper[:2], axis=1) >= 0.1)
    # Every goal in the air: z = table height + 0.2 + U(0, 0.25).
    assert_spans(goals[:, 2] - env.height_offset, 0.2, 0.45, "goal height above the table")


def test_pnp_obstacle_starts_and_goals() -> None:
    env = make("dcrl/FetchPnPObstacle-v0")
    starts, goals = reset_many(env, 2000)
    gripper = env.initial_gripper_xpos

    # Wall: half-size (0.3, 0.02, 0.05) at (1.3, 0.8, 0.45).
    (wall,) = env.obstacles
    np.testing.assert_allclose(wall.center, [1.3, 0.8, 0.45])
    np.testing.assert_allclose(wall.half_size, [0.3, 0.02, 0.05])

    # Start: gripper xy + U(-0.15, 0.15)^2, >= 0.1 m from the gripper, y below the wall by 6 cm.
    assert_spans(starts[:, 0], gripper[0] - 0.15, gripper[0] + 0.15, "start x")
    assert_spans(starts[:, 1], gripper[1] - 0.15, 0.8 - 0.06, "start y")
    assert np.all(np.linalg.norm(starts[:, :2] - gripper[:2], axis=1) >= 0.1)

    # Goal: x ~ U(1.075, 1.45), y ~ U(0.85 + 0.025, 1.1 - 0.025); z on the table, or half the time + U(0, 0.35).
    assert_spans(goals[:, 0], 1.075, 1.45, "goal x")
    assert_spans(goals[:, 1], 0.85 + BLOCK_HALF_SIZE, 1.1 - BLOCK_HALF_SIZE, "goal y")
    lift = goals[:, 2] - env.height_offset
    in_air = lift > 0
    assert 0.45 < in_air.mean() < 0.55
    assert_spans(lift[in_air], 0.0, 0.35, "goal lift")

    assert not footprint_overlaps(env.obstacles, starts, BLOCK_HALF_SIZE).any()
    assert not footprint_overlaps(env.obstacles, goals, BLOCK_HALF_SIZE).any()
    assert np.all(starts[:, 1] < 0.8) and np.all(goals[:, 1] > 0.8)  # opposite sides of the wall


def test_throw_ball_starts_and_goals() -> None:
    env = make("dcrl/FetchThrowBall-v0")
    gripper = env.initial_gripper_xpos
    # The robot base is 0.355 m further back than in FetchPush (slide0 0.05 instead of 0.405).
    push_gripper = make("FetchPickAndPlace-v4").initial_gripper_xpos
    np.testing.assert_allclose(gripper[0], push_gripper[0] - 0.355, atol=0.03)

    env.reset(seed=777)
    starts, goals = [], []
    for _ in range(200):  # each reset closes the gripper on the ball: 200 are plenty to show the goals' spans
        observation, _ = env.reset()
        assert env.ball_is_held()
        starts.append(observation["achieved_goal"])
        goals.append(observation["desired_goal"])
    starts, goals = np.array(starts), np.array(goals)

    assert np.all(starts[:, 2] > TABLE_TOP + BALL_RADIUS)  # held above the table, never resting on it
    # Goal: gripper start + U(-0.3, 0.3)^3 + (0.4, 0, 0), z at the ball's resting height on the table.
    assert_spans(goals[:, 0], gripper[0] + 0.1, gripper[0] + 0.7, "goal x")
    assert_spans(goals[:, 1], gripper[1] - 0.3, gripper[1] + 0.3, "goal y")
    np.testing.assert_allclose(goals[:, 2], env.height_offset)
    np.testing.assert_allclose(env.height_offset, TABLE_TOP + BALL_RADIUS, atol=2e-3)
    # On the larger table: half-size (0.625, 0.45) around (1.324, 0.75).
    assert np.all(np.abs(goals[:, 0] - 1.324) < 0.625) and np.all(np.abs(goals[:, 1] - 0.75) < 0.45)

    # Out of reach: the farthest the gripper gets in +x at table height within an episode, versus the goals.
    env.reset(seed=0)
    for _ in range(50):
        gripper_z = env.data.site("robot0:grip").xpos[2]
        env.step(np.array([1.0, 0.0, np.clip((0.46 - gripper_z) / 0.05, -1.0, 1.0), -1.0]))
    reach_x = env.data.site("robot0:grip").xpos[0]
    assert np.mean(goals[:, 0] > reach_x + 0.05) > 0.3, f"the gripper reaches x = {reach_x:.3f}, most goals too"


# --- the obstacles obstruct ---------------------------------------------------------------------------------------


def place_block(env: gym.Env, xy: tuple[float, float]) -> None:
    qpos = env.data.joint("object0:joint").qpos
    qpos[:2] = xy
    mujoco.mj_forward(env.model, env.data)


def move_gripper_to(env: gym.Env, target: np.ndarray, steps: int = 15) -> None:
    for _ in range(steps):
        offset = target - env.data.site("robot0:grip").xpos
        if np.linalg.norm(offset) < 0.01:
            return
        env.step(np.array([*np.clip(offset / 0.05, -1.0, 1.0), -1.0]))


def straight_push(
    env: gym.Env, start_xy: tuple[float, float], direction: tuple[float, float], travel: float
) -> np.ndarray:
    """Push the block from `start_xy` along `direction` for up to `travel` metres, gripper closed, along a straight
    line; returns the block's path (one row a step)."""
    env.reset(seed=0)
    place_block(env, start_xy)
    start = env.data.site("object0").xpos.copy()
    line = np.array([*direction, 0.0]) / np.linalg.norm(direction)
    # The fingers reach 3.85 cm either side of the grip site and sit above it: start 8 cm behind the block, with the
    # grip site 1 cm below the block's centre so that the fingers meet the block low and do not tip it over.
    behind = start - 0.08 * line
    behind[2] = start[2] - 0.01
    above = np.array([*behind[:2], 0.56])
    move_gripper_to(env, np.array([*env.data.site("robot0:grip").xpos[:2], 0.56]))
    move_gripper_to(env, above)
    move_gripper_to(env, behind)
    path = []
    for _ in range(60):
        block = env.data.site("object0").xpos.copy()
        path.append(block)
        if np.dot(block - start, line) >= travel:
            break
        along = np.dot(env.data.site("robot0:grip").xpos - behind, line)
        move_gripper_to(env, behind + (along + 0.025) * line, steps=1)
    return np.array(path)


def test_push_obstacle_wall_stops_a_straight_push() -> None:
    env = make("dcrl/FetchPushObstacle-v0")
    path = straight_push(env, (1.40, 0.60), (-1.0, 0.0), travel=0.25)  # at wall1 (y 0.41 to 0.69)
    assert path[:, 0].min() >= 1.25 + 0.02 + BLOCK_HALF_SIZE - 0.003, "the block went into the wall"
    assert path[-1, 0] < 1.34, "the push never reached the wall"


def test_push_obstacle_gap_lets_a_straight_push_through() -> None:
    env = make("dcrl/FetchPushObstacle-v0")
    path = straight_push(env, (1.40, 0.75), (-1.0, 0.0), travel=0.25)  # the gap: y 0.69 to 0.81
    assert path[-1, 0] <= 1.25 - 0.02 - BLOCK_HALF_SIZE, "the block did not get through the gap"
    np.testing.assert_allclose(path[-1, 1:], [0.75, TABLE_TOP + BLOCK_HALF_SIZE], atol=0.01)
    env.goal = np.array([1.15, 0.75, env.height_offset])  # a goal of the task's own distribution
    _, reward, _, _, info = env.step(np.zeros(4))
    assert info["is_success"] == 1.0 and reward == 0.0


def test_pnp_obstacle_wall_stops_a_push_along_the_table() -> None:
    env = make("dcrl/FetchPnPObstacle-v0")
    path = straight_push(env, (1.30, 0.66), (0.0, 1.0), travel=0.3)
    assert path[:, 1].max() <= 0.8 - 0.02 - BLOCK_HALF_SIZE + 0.003, "the block went into the wall"
    assert path[-1, 1] > 0.72, "the push never reached the wall"
    # The same push without the wall (FetchPnPInAir has the same table) carries the block past y = 0.8.
    free_path = straight_push(make("dcrl/FetchPnPInAir-v0"), (1.30, 0.66), (0.0, 1.0), travel=0.3)
    assert free_path[-1, 1] > 0.9


# --- FetchThrowBall's ball ----------------------------------------------------------------------------------------


def test_throw_ball_is_held_between_the_fingers_after_reset() -> None:
    env = make("dcrl/FetchThrowBall-v0")
    for seed in range(20):
        observation, _ = env.reset(seed=seed)
        assert env.ball_is_held()
        fingers = (
            env.data.body("robot0:l_gripper_finger_link").xpos,
            env.data.body("robot0:r_gripper_finger_link").xpos,
        )
        between = (fingers[0] + fingers[1]) / 2
        np.testing.assert_allclose(observation["achieved_goal"], between, atol=0.015)
        # The fingers are commanded closed (each joint's range is 0 to 0.05) but the ball keeps them apart.
        assert np.all(observation["observation"][9:11] > 0.005)


def test_throw_ball_opening_the_gripper_drops_it_onto_the_table() -> None:
    env = make("dcrl/FetchThrowBall-v0")
    observation, _ = env.reset(seed=5)
    held_at = observation["achieved_goal"].copy()
    for _ in range(25):
        observation, *_ = env.step(np.array([0.0, 0.0, 0.0, 1.0]))
    assert not env.ball_is_held()
    ball = observation["achieved_goal"]
    np.testing.assert_allclose(ball[2], env.height_offset, atol=2e-3)  # resting on the table top
    np.testing.assert_allclose(ball[:2], held_at[:2], atol=0.1)  # below where it was let go
    assert np.all(np.abs(env.data.joint("object0:joint").qvel) < 0.05)  # and has come to rest there


# --- reward -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", PAPER_TASK_IDS)
def test_batched_compute_reward_agrees_with_is_success(env_id: str) -> None:
    env = make(env_id)
    rng = np.random.default_rng(0)
    achieved, desired, rewards, successes = [], [], [], []
    env.reset(seed=0)
    for step in range(200):
        if step % 50 == 0:
            env.reset()
        if step % 2 == 0:  # half the steps aim at a goal near the object: sparse successes otherwise never occur
            offset = rng.normal(size=3)
            env.goal = env.data.site("object0").xpos + offset / np.linalg.norm(offset) * rng.uniform(0.0, 0.1)
        observation, reward, _, _, info = env.step(rng.uniform(-1.0, 1.0, size=4))
        achieved.append(observation["achieved_goal"])
        desired.append(observation["desired_goal"])
        rewards.append(reward)
        successes.append(info["is_success"])
    successes_array = np.array(successes)
    assert 0 < successes_array.sum() < len(successes)
    batched = env.compute_reward(np.array(achieved), np.array(desired), None)
    assert batched.shape == (200,)
    np.testing.assert_array_equal(batched, np.array(rewards))
    np.testing.assert_array_equal(batched, successes_array - 1.0)
    distances = np.linalg.norm(np.array(achieved) - np.array(desired), axis=1)
    np.testing.assert_array_equal(successes_array == 1.0, distances < THRESHOLD)


# --- rendering ----------------------------------------------------------------------------------------------------


def load_png(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def test_write_png_round_trips(tmp_path: Path) -> None:
    image = np.random.default_rng(0).integers(0, 256, size=(7, 11, 3), dtype=np.uint8)
    write_png(tmp_path / "image.png", image)
    np.testing.assert_array_equal(load_png(tmp_path / "image.png"), image)
    with pytest.raises(ValueError, match="H x W x 3 uint8"):
        write_png(tmp_path / "bad.png", image.astype(np.float32))
    assert image_name("dcrl/FetchPushObstacle-v0") == "FetchPushObstacle.png"


@pytest.mark.skipif(
    ctypes.util.find_library("OSMesa") is None,
    reason="OSMesa not found (software OpenGL for offscreen MuJoCo rendering): apt-get install -y libosmesa6",
)
def test_render_writes_a_picture_of_each_task(processes: ProcessOwner, tmp_path: Path) -> None:
    # A subprocess: MUJOCO_GL must be chosen before this process's first renderer, which may already exist.
    environment = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    command = [
        sys.executable,
        "-m",
        "dcrl.core.envs.render",
        "--out",
        str(tmp_path),
        "--width",
        "160",
        "--height",
        "120",
    ]
    result = processes.run(command, timeout=600, env=environment)
    assert result.returncode == 0, result.stderr
    for env_id in PAPER_TASK_IDS:
        path = tmp_path / image_name(env_id)
        image = load_png(path)
        assert image.shape == (120, 160, 3)
        assert image.std() > 10, f"{path.name} is nearly uniform: nothing rendered"
