"""The paper's four new Fetch tasks (Section V.A), built on gymnasium-robotics' maintained MuJoCo Fetch classes.

Importing this module registers them with gymnasium under the `dcrl/` namespace (their specs, which need no
simulator, are in `dcrl.core.envs.tasks`):

| gymnasium id                | built on                   | what changes                                             |
|-----------------------------|----------------------------|----------------------------------------------------------|
| `dcrl/FetchPushObstacle-v0` | FetchPush-v4               | two walls split the table, the block must go via the gap |
| `dcrl/FetchPnPInAir-v0`     | FetchPickAndPlace-v4       | every goal 0.20 to 0.45 m above the table                |
| `dcrl/FetchPnPObstacle-v0`  | FetchPickAndPlace-v4       | a wall across the table between the start and the goals  |
| `dcrl/FetchThrowBall-v0`    | a larger Fetch table scene | a bouncy ball held in the gripper, goals out of reach    |

The geometry and the start and goal distributions are those of docs/tasks.md; the scenes are this package's XML in
`assets/`, which include gymnasium-robotics' own Fetch robot and materials (see `load_scene`), and what else sets one
scene's env apart is a row of the scene table below (`Scene`). All four keep the Fetch observation (25-D), action
(4-D), goal (3-D, the object's position), sparse reward (0 within 0.05 m of the goal, else -1), 20 substeps and
50 steps.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar
from xml.etree import ElementTree

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.utils import EzPickle

from dcrl.core.envs.tasks import FETCH_DISTANCE_THRESHOLD, TASKS

with contextlib.redirect_stderr(io.StringIO()):  # gymnasium_robotics prints a notice about Adroit envs on import
    import gymnasium_robotics.envs as _gymnasium_robotics_envs
    from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv
    from gymnasium_robotics.envs.fetch.pick_and_place import MujocoFetchPickAndPlaceEnv
    from gymnasium_robotics.envs.robot_env import MujocoRobotEnv

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
"""This package's scene XML files."""

_GYMNASIUM_ROBOTICS_ASSETS = Path(_gymnasium_robotics_envs.__file__).resolve().parent / "assets"

N_SUBSTEPS = 20
RENDER_SIZE = 480
"""gymnasium-robotics' default frame size."""

# Fetch's standard base placement (FetchPush-v4 and FetchPickAndPlace-v4); FetchThrowBall moves slide0 back.
_ROBOT_BASE_SLIDE0 = 0.405
_ROBOT_BASE_SLIDE1 = 0.48
_ROBOT_BASE_SLIDE2 = 0.0
_IDENTITY_QUAT = [1.0, 0.0, 0.0, 0.0]

_OBJECT_RANGE = 0.15
"""Block start: gripper xy + U(-0.15, 0.15)^2 on every block task (docs/tasks.md), as in FetchPush-v4."""
_MIN_START_DISTANCE = 0.1
"""...resampled until at least 0.1 m (in xy) from the gripper."""

PNP_IN_AIR_MIN_HEIGHT = 0.2
PNP_IN_AIR_MAX_HEIGHT = 0.45
"""FetchPnP-InAir goals lie 0.20 to 0.45 m above the table (MEGA's hard pick-and-place)."""

PNP_OBSTACLE_START_CLEARANCE = 0.06
"""FetchPnP-Obstacle: the block's centre starts at least 6 cm below the wall's centre line in y."""
PNP_OBSTACLE_GOAL_X = (1.075, 1.45)
PNP_OBSTACLE_GOAL_Y = (0.85, 1.1)
"""FetchPnP-Obstacle goal box beyond the wall (the y range is narrowed by the block half-size on both sides)."""
PNP_OBSTACLE_AIR_PROBABILITY = 0.5
PNP_OBSTACLE_MAX_AIR = 0.35

PUSH_OBSTACLE_GOAL_MIN_X = 1.075
PUSH_OBSTACLE_GOAL_Y = (0.5, 1.0)
"""FetchPush-Obstacle goals: x from 1.075 (+ block half-size) up to the wall's near face, y in 0.5 to 1.0."""

THROW_RANDOM_HOLD_STEPS = 10
"""Each reset moves the held ball with 10 random steps, so that episodes start from different poses."""

_GRIPPER_OPEN = 1.0
_GRIPPER_CLOSED = -1.0


@dataclass(frozen=True)
class Camera:
    """A MuJoCo free-camera pose: the view that "human" and "rgb_array" show."""

    distance: float
    azimuth: float
    elevation: float
    lookat: tuple[float, float, float]

    def config(self) -> dict[str, float | np.ndarray]:
        """The pose as gymnasium's MuJoCo renderer takes it (an env's `default_camera_config`)."""
        return {
            "distance": self.distance,
            "azimuth": self.azimuth,
            "elevation": self.elevation,
            "lookat": np.array(self.lookat),
        }


@dataclass(frozen=True)
class Scene:
    """One of this package's Fetch scenes and the gymnasium-robotics settings that its task's env is built with.

    The defaults are FetchPush-v4's; each scene states how it differs.
    """

    xml: str
    """The scene's file in `assets/`."""
    camera: Camera
    object_rest: tuple[float, float, float]
    """Where the object sits while the scene is set up; each task's reset then places it."""
    obstacle_geoms: tuple[str, ...] = ()
    """The scene's walls, by geom name: each a world-fixed, unrotated box (`Box.of_geom`)."""
    robot_base_x: float = _ROBOT_BASE_SLIDE0
    """The robot base's slide0 joint: how far along x the whole robot stands."""
    block_gripper: bool = False
    """The fingers are held closed (a push task)."""
    gripper_extra_height: float = 0.0
    """How far above the object's resting height the gripper starts."""
    # The settings of gymnasium-robotics' own start and goal samplers. The block tasks here draw their starts and
    # goals themselves; FetchThrowBall's goals use target_offset and target_range.
    target_in_the_air: bool = False
    target_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    object_range: float = _OBJECT_RANGE
    target_range: float = _OBJECT_RANGE


# Each view shows what makes the task: the walls and the gap, the wall and the goals beyond it, the goal in the air,
# the ball in the gripper above the large table.
PUSH_OBSTACLE_SCENE = Scene(
    xml="push_obstacle.xml",
    camera=Camera(1.5, 215.0, -50.0, (1.25, 0.75, 0.42)),
    object_rest=(1.45, 1.0, 0.425),
    obstacle_geoms=("wall0", "wall1"),
    block_gripper=True,
)
PNP_OBSTACLE_SCENE = Scene(
    xml="pick_and_place_obstacle.xml",
    camera=Camera(1.4, 150.0, -30.0, (1.3, 0.75, 0.5)),
    object_rest=(1.3, 0.65, 0.425),
    obstacle_geoms=("wall0",),
    gripper_extra_height=0.2,
    target_in_the_air=True,
)
THROW_BALL_SCENE = Scene(
    xml="throw_ball.xml",
    camera=Camera(1.6, 150.0, -25.0, (1.25, 0.75, 0.5)),
    # The ball rests on the far corner of the table until _env_setup puts it in the gripper.
    object_rest=(1.7, 1.1, 0.43),
    # 0.355 m further back than Fetch's usual 0.405: the gripper starts near x = 1.0, the goals lie beyond its reach.
    robot_base_x=0.05,
    # Goals: gripper start + U(-0.3, 0.3)^3 + (0.4, 0, 0), on the table.
    target_offset=(0.4, 0.0, 0.0),
    object_range=0.0,
    target_range=0.3,
)
PNP_IN_AIR_CAMERA = Camera(1.4, 150.0, -20.0, (1.3, 0.75, 0.6))
"""FetchPnP-InAir keeps FetchPickAndPlace-v4's own scene; only the view is its own."""


def load_scene(scene_path: Path) -> mujoco.MjModel:
    """Compile one of this package's scenes, resolving its gymnasium-robotics includes first.

    The scenes include gymnasium-robotics' Fetch `shared.xml` (materials, meshes, the mocap weld) and `robot.xml`
    by bare name and leave the mesh and texture folders unset; MuJoCo resolves relative paths against the main
    file's folder, so they are made absolute here, against the installed gymnasium-robotics, and the result is
    compiled from memory (no generated files).
    """
    root = ElementTree.parse(scene_path).getroot()
    compiler = root.find("compiler")
    if compiler is None:
        compiler = ElementTree.SubElement(root, "compiler")
    compiler.set("meshdir", str(_GYMNASIUM_ROBOTICS_ASSETS / "stls" / "fetch"))
    compiler.set("texturedir", str(_GYMNASIUM_ROBOTICS_ASSETS / "textures"))
    for include in root.iter("include"):
        include.set("file", str(_GYMNASIUM_ROBOTICS_ASSETS / "fetch" / include.attrib["file"]))
    return mujoco.MjModel.from_xml_string(ElementTree.tostring(root, encoding="unicode"))


@dataclass(frozen=True, eq=False)
class Box:
    """An axis-aligned box in world coordinates: an obstacle (a static, unrotated box geom of the scene)."""

    center: np.ndarray
    half_size: np.ndarray

    @classmethod
    def of_geom(cls, model: mujoco.MjModel, geom_name: str) -> Box:
        """The box of a world-fixed, unrotated box geom."""
        geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, geom_name)
        if geom_id < 0:
            raise KeyError(f"no geom named {geom_name!r}")
        return cls(center=model.geom_pos[geom_id].copy(), half_size=model.geom_size[geom_id].copy())

    @property
    def low(self) -> np.ndarray:
        return self.center - self.half_size

    @property
    def high(self) -> np.ndarray:
        return self.center + self.half_size

    def overlaps(self, center: np.ndarray, half_size: np.ndarray) -> bool:
        """Whether a box of `half_size` around `center` intersects this one (touching faces do not count)."""
        return bool(np.all(np.abs(np.asarray(center) - self.center) < self.half_size + np.asarray(half_size)))


class _PaperTask:
    """What every task here shares, before its gymnasium-robotics env in the bases: the constructor's four arguments,
    from which pickling rebuilds the task."""

    def __init__(
        self,
        reward_type: str = "sparse",
        render_mode: str | None = None,
        width: int = RENDER_SIZE,
        height: int = RENDER_SIZE,
    ) -> None:
        arguments = {"reward_type": reward_type, "render_mode": render_mode, "width": width, "height": height}
        self._build(arguments)
        # Pickling rebuilds the task from its own constructor's arguments, which are these four for every task; the
        # parent env recorded its own (the camera among them), replaced here.
        EzPickle.__init__(self, **arguments)  # type: ignore[arg-type]  # every task is an EzPickle too

    def _build(self, arguments: dict[str, Any]) -> None:
        """The env's construction with the four arguments: its gymnasium-robotics env's, then its own."""
        raise NotImplementedError


class _SceneFetchEnv(_PaperTask, MujocoFetchEnv, EzPickle):
    """A gymnasium-robotics MuJoCo Fetch env whose scene is one of this package's XML files (see `load_scene`)."""

    scene: ClassVar[Scene]
    """Each task's class names its scene."""

    def _build(self, arguments: dict[str, Any]) -> None:
        scene = self.scene
        MujocoFetchEnv.__init__(
            self,
            default_camera_config=scene.camera.config(),
            model_path=str(ASSETS_DIR / scene.xml),
            initial_qpos={
                "robot0:slide0": scene.robot_base_x,
                "robot0:slide1": _ROBOT_BASE_SLIDE1,
                "robot0:slide2": _ROBOT_BASE_SLIDE2,
                "object0:joint": [*scene.object_rest, *_IDENTITY_QUAT],
            },
            n_substeps=N_SUBSTEPS,
            has_object=True,
            block_gripper=scene.block_gripper,
            gripper_extra_height=scene.gripper_extra_height,
            target_in_the_air=scene.target_in_the_air,
            target_offset=np.array(scene.target_offset),
            obj_range=scene.object_range,
            target_range=scene.target_range,
            distance_threshold=FETCH_DISTANCE_THRESHOLD,
            **arguments,
        )
        self.obstacles: tuple[Box, ...] = tuple(Box.of_geom(self.model, name) for name in scene.obstacle_geoms)
        self._measure_scene()

    def _measure_scene(self) -> None:
        """Read what the task's sampling needs from the compiled scene (walls, the block's size); once, when built."""

    # Set by BaseRobotEnv: the joint -> qpos dict passed in, replaced by the full qpos once the scene is set up.
    initial_qpos: dict[str, float | list[float]] | np.ndarray

    def _initialize_simulation(self) -> None:
        # MujocoRobotEnv._initialize_simulation, except that the model comes from load_scene instead of from_xml_path.
        self.model = load_scene(Path(self.fullpath))
        self.data = self._mujoco.MjData(self.model)
        self._model_names = self._utils.MujocoModelNames(self.model)
        self.model.vis.global_.offwidth = self.width
        self.model.vis.global_.offheight = self.height
        self._env_setup(initial_qpos=self.initial_qpos)
        self.initial_time = self.data.time
        self.initial_qpos = np.copy(self.data.qpos)
        self.initial_qvel = np.copy(self.data.qvel)

    def _object_half_size(self) -> np.ndarray:
        return self.model.geom_size[self._model_names.geom_name2id["object0"]].copy()

    def _restore_initial_state(self) -> None:
        # MujocoRobotEnv's reset: the state captured after _env_setup; MujocoFetchEnv's own reset would also place the
        # object with FetchPush's start distribution, which each task here replaces with its own.
        MujocoRobotEnv._reset_sim(self)

    def _place_object(self, xy: np.ndarray) -> None:
        object_qpos = self._utils.get_joint_qpos(self.model, self.data, "object0:joint")
        object_qpos[:2] = xy
        self._utils.set_joint_qpos(self.model, self.data, "object0:joint", object_qpos)
        self._mujoco.mj_forward(self.model, self.data)

    def _sample_block_start(self, on_start_side: Callable[[np.ndarray], bool]) -> np.ndarray:
        """Gripper xy + U(-0.15, 0.15)^2, resampled until 0.1 m from the gripper and on the task's start side."""
        gripper_xy = self.initial_gripper_xpos[:2]
        while True:
            xy = gripper_xy + self.np_random.uniform(-_OBJECT_RANGE, _OBJECT_RANGE, size=2)
            if np.linalg.norm(xy - gripper_xy) >= _MIN_START_DISTANCE and on_start_side(xy):
                return xy

    def _advance(self, action: np.ndarray) -> None:
        """One control step (20 substeps) without computing an observation: for scripted motions inside reset."""
        self._set_action(action)
        self._mujoco_step(action)
        self._step_callback()


class FetchPushObstacleEnv(_SceneFetchEnv):
    """FetchPush with two walls across the table at x = 1.25 and a 12 cm gap between them (y 0.69 to 0.81).

    The gripper is blocked closed (a push task). The block starts on the gripper's side (x > 1.25), at least 0.1 m
    from the gripper; every goal lies on the table on the other side of the walls, so the block has to be pushed
    through the gap.
    """

    scene = PUSH_OBSTACLE_SCENE

    def _measure_scene(self) -> None:
        self.object_half_size = self._object_half_size()
        wall = self.obstacles[0]
        self._wall_x = float(wall.center[0])
        # The block's centre must clear the wall by the wall's and its own half-widths on either side.
        self._wall_clearance = float(wall.half_size[0] + self.object_half_size[0])

    def _reset_sim(self) -> bool:
        self._restore_initial_state()
        self._place_object(self._sample_block_start(lambda xy: xy[0] - self._wall_x > self._wall_clearance))
        return True

    def _sample_goal(self) -> np.ndarray:
        x = self.np_random.uniform(
            PUSH_OBSTACLE_GOAL_MIN_X + self.object_half_size[0], self._wall_x - self._wall_clearance
        )
        y = self.np_random.uniform(*PUSH_OBSTACLE_GOAL_Y)
        return np.array([x, y, self.height_offset])


class FetchPnPInAirEnv(_PaperTask, MujocoFetchPickAndPlaceEnv):
    """FetchPickAndPlace-v4 with every goal in the air: 0.20 to 0.45 m above the table (MEGA's "hard" variant).

    Same scene, start distribution and goal xy (gripper xy + U(-0.15, 0.15)^2) as FetchPickAndPlace-v4.
    """

    def _build(self, arguments: dict[str, Any]) -> None:
        MujocoFetchPickAndPlaceEnv.__init__(self, default_camera_config=PNP_IN_AIR_CAMERA.config(), **arguments)

    def _sample_goal(self) -> np.ndarray:
        goal = self.initial_gripper_xpos[:3] + self.np_random.uniform(-self.target_range, self.target_range, size=3)
        goal[2] = self.height_offset + self.np_random.uniform(PNP_IN_AIR_MIN_HEIGHT, PNP_IN_AIR_MAX_HEIGHT)
        return goal


class FetchPnPObstacleEnv(_SceneFetchEnv):
    """FetchPickAndPlace with a 10 cm-high wall across the table at y = 0.8, between the block and the goals.

    The block starts on the near side (y at most 0.74), at least 0.1 m from the gripper; goals lie beyond the wall
    (y 0.875 to 1.075), half of them on the table and half lifted by U(0, 0.35): the block must be carried over.
    """

    scene = PNP_OBSTACLE_SCENE

    def _measure_scene(self) -> None:
        self.object_half_size = self._object_half_size()
        self._wall_y = float(self.obstacles[0].center[1])

    def _reset_sim(self) -> bool:
        self._restore_initial_state()
        start_limit = self._wall_y - PNP_OBSTACLE_START_CLEARANCE
        self._place_object(self._sample_block_start(lambda xy: xy[1] < start_limit))
        return True

    def _sample_goal(self) -> np.ndarray:
        half = self.object_half_size
        x = self.np_random.uniform(*PNP_OBSTACLE_GOAL_X)
        y = self.np_random.uniform(PNP_OBSTACLE_GOAL_Y[0] + half[1], PNP_OBSTACLE_GOAL_Y[1] - half[1])
        z = self.height_offset
        if self.np_random.uniform() < PNP_OBSTACLE_AIR_PROBABILITY:
            z += self.np_random.uniform(0.0, PNP_OBSTACLE_MAX_AIR)
        return np.array([x, y, z])


class FetchThrowBallEnv(_SceneFetchEnv):
    """A Fetch arm holding a rubber ball above a large table; the goals lie on the table beyond the arm's reach.

    Built once, at construction: open the gripper, put the ball on the table between the fingers, close them and
    lift. Each reset restores that held state and takes 10 random steps with the gripper closed, so the ball starts
    between the fingers at a random pose; to reach a goal the agent has to throw it (or let it roll).
    """

    scene = THROW_BALL_SCENE

    def _env_setup(self, initial_qpos: dict[str, float | list[float]]) -> None:
        # The standard Fetch setup: the gripper moves to its start (at the ball's height: gripper_extra_height 0),
        # initial_gripper_xpos is recorded for the goals and height_offset is the resting ball's centre height.
        super()._env_setup(initial_qpos)
        self._grasp_ball()

    def _grasp_ball(self) -> None:
        """Open the gripper, put the ball on the table between the fingers, close them, lift (docs/tasks.md)."""
        for _ in range(5):
            self._advance(np.array([0.0, 0.0, 0.0, _GRIPPER_OPEN]))
        grip = self._utils.get_site_xpos(self.model, self.data, "robot0:grip")
        ball_qpos = np.array([grip[0], grip[1], self.height_offset, *_IDENTITY_QUAT])
        self._utils.set_joint_qpos(self.model, self.data, "object0:joint", ball_qpos)
        self._utils.set_joint_qvel(self.model, self.data, "object0:joint", np.zeros(6))
        self._mujoco.mj_forward(self.model, self.data)
        for _ in range(10):
            self._advance(np.array([0.0, 0.0, 0.0, _GRIPPER_CLOSED]))
        for _ in range(10):
            self._advance(np.array([0.0, 0.0, 0.5, _GRIPPER_CLOSED]))
        if not self.ball_is_held():
            raise RuntimeError("FetchThrowBall: the gripper failed to grasp the ball while building the scene")

    def ball_is_held(self) -> bool:
        """Whether both fingers touch the ball and nothing else does."""
        ball = self._model_names.geom_name2id["object0"]
        touching: set[int] = set()
        for contact in self.data.contact[: self.data.ncon]:
            if ball in (contact.geom1, contact.geom2):
                other = contact.geom2 if contact.geom1 == ball else contact.geom1
                touching.add(int(self.model.geom_bodyid[other]))
        fingers = {
            self._model_names.body_name2id["robot0:l_gripper_finger_link"],
            self._model_names.body_name2id["robot0:r_gripper_finger_link"],
        }
        return touching == fingers

    def _reset_sim(self) -> bool:
        self._restore_initial_state()
        for _ in range(THROW_RANDOM_HOLD_STEPS):
            move = self.np_random.uniform(-1.0, 1.0, size=3)
            self._advance(np.array([*move, _GRIPPER_CLOSED]))
        # A random walk that loses the ball is rejected: BaseRobotEnv.reset retries until this returns True.
        return self.ball_is_held()

    def _sample_goal(self) -> np.ndarray:
        offset = self.np_random.uniform(-self.target_range, self.target_range, size=3)
        goal = self.initial_gripper_xpos[:3] + offset + self.target_offset
        goal[2] = self.height_offset
        return goal


ENV_CLASSES: dict[str, type[gym.Env]] = {
    "dcrl/FetchPushObstacle-v0": FetchPushObstacleEnv,
    "dcrl/FetchPnPInAir-v0": FetchPnPInAirEnv,
    "dcrl/FetchPnPObstacle-v0": FetchPnPObstacleEnv,
    "dcrl/FetchThrowBall-v0": FetchThrowBallEnv,
}
"""Each of the paper's tasks by gymnasium id; `dcrl.core.envs.tasks.TASKS` holds their specs under the same ids."""


def _register() -> None:
    for env_id, env_class in ENV_CLASSES.items():
        if env_id not in gym.registry:  # re-import (or importlib.reload) must not register twice
            gym.register(
                id=env_id,
                entry_point=f"{__name__}:{env_class.__name__}",
                max_episode_steps=TASKS[env_id].max_episode_steps,
            )


_register()
