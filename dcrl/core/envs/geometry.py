"""Where a task's table, walls and desired goals lie in the table's x-y plane: what a goal scatter draws around goals.

`scene_geometry(env_id)` builds the task's env once per process (cached) and reads the table and the walls from its
compiled MuJoCo scene and the desired-goal region from its own goal sampler; `geometry_of_env` does the reading on
an env already built. Importing this module loads no simulator: MuJoCo comes with the first env.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import gymnasium as gym

Rectangle = tuple[float, float, float, float]
"""An axis-aligned rectangle of the x-y plane: (x0, x1, y0, y1), x0 <= x1 and y0 <= y1."""

TABLE_BODY = "table0"
"""The table's body in every Fetch scene, gymnasium-robotics' and dcrl's."""

DESIRED_GOAL_SAMPLES = 4000
"""Goals drawn from the task's sampler to measure its region: the goal boxes are uniform, so the bounding box of
4000 draws falls short of each edge by about 1/4000 of the box's width (below a millimetre on every task)."""


@dataclass(frozen=True)
class SceneGeometry:
    """A task's scene as the goal scatter draws it: the table top, the walls on it and the desired-goal region."""

    env_id: str
    table: Rectangle
    """The table top's outline."""
    table_height: float
    """z of the table's top surface: an object whose centre is lower has fallen off the table."""
    obstacles: tuple[Rectangle, ...]
    """The footprint of each wall of the scene (none on gymnasium-robotics' tasks)."""
    desired_region: Rectangle
    """The bounding box of the task's desired goals in x-y (every Fetch task draws them uniformly in a box)."""

    def __post_init__(self) -> None:
        for name, rectangle in [("table", self.table), ("desired_region", self.desired_region)] + [
            ("obstacle", obstacle) for obstacle in self.obstacles
        ]:
            check_rectangle(rectangle, name)
        if not np.isfinite(self.table_height):
            raise ValueError(f"table_height must be finite, got {self.table_height}")


def check_rectangle(rectangle: tuple[float, ...], name: str = "rectangle") -> Rectangle:
    """`rectangle` as floats, refused unless it is four finite numbers (x0, x1, y0, y1) with x0 <= x1, y0 <= y1."""
    values = tuple(float(v) for v in rectangle)
    if len(values) != 4 or not all(np.isfinite(values)):
        raise ValueError(f"{name} must be four finite numbers (x0, x1, y0, y1), got {rectangle!r}")
    x0, x1, y0, y1 = values
    if x0 > x1 or y0 > y1:
        raise ValueError(f"{name} {rectangle!r} has x0 > x1 or y0 > y1; allowed: x0 <= x1 and y0 <= y1")
    return (x0, x1, y0, y1)


def box_extent(center: np.ndarray, half_size: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned bounds (low, high) of a box of `half_size` around `center` turned by the 3x3 `rotation`.

    A corner is center + R @ (+-h); the farthest along world axis i is sum_j |R_ij| h_j, so the half extents are
    |R| @ h (exact for any rotation; h itself for the unrotated tables and walls of the Fetch scenes).
    """
    center = np.asarray(center, dtype=np.float64)
    half_extent = np.abs(np.asarray(rotation, dtype=np.float64).reshape(3, 3)) @ np.asarray(half_size, np.float64)
    return center - half_extent, center + half_extent


def bounding_rectangle(points: np.ndarray) -> Rectangle:
    """The x-y bounding box of `points` (N >= 1, >= 2 coordinates)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[0] < 1 or points.shape[1] < 2:
        raise ValueError(f"points must have shape (N >= 1, >= 2), got {points.shape}")
    low, high = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    return (float(low[0]), float(high[0]), float(low[1]), float(high[1]))


def table_top(model: Any, data: Any, body: str = TABLE_BODY) -> tuple[Rectangle, float]:
    """The outline and top-surface height of the union of the box geoms of `body` in a compiled MuJoCo scene.

    Read from the geoms' world poses (`data` after mj_forward), so a table placed by its body's position or turned
    is measured where it stands.
    """
    import mujoco

    body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if body_id < 0:
        raise ValueError(f"the scene has no body named {body!r}; a Fetch scene's table is {TABLE_BODY!r}")
    boxes = [
        box_extent(data.geom_xpos[geom], model.geom_size[geom], data.geom_xmat[geom])
        for geom in np.flatnonzero(model.geom_bodyid == body_id)
        if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_BOX
    ]
    if not boxes:
        raise ValueError(f"body {body!r} has no box geom to measure the table by")
    low = np.min([b[0] for b in boxes], axis=0)
    high = np.max([b[1] for b in boxes], axis=0)
    return (float(low[0]), float(high[0]), float(low[1]), float(high[1])), float(high[2])


def geometry_of_env(env: gym.Env, samples: int = DESIRED_GOAL_SAMPLES, seed: int = 0) -> SceneGeometry:
    """The scene geometry of a built Fetch env (gymnasium-robotics' or dcrl's), leaving its state and generator
    as they were: the desired goals are drawn from the task's own sampler with a generator of their own."""
    fetch: Any = env.unwrapped
    model, data = fetch.model, fetch.data
    table, height = table_top(model, data)
    walls = getattr(fetch, "obstacles", ())  # dcrl's scenes keep their walls as boxes (dcrl.core.envs.paper.Box)
    obstacles = tuple((float(b.low[0]), float(b.high[0]), float(b.low[1]), float(b.high[1])) for b in walls)
    # _sample_goal reads the generator and the start pose recorded when the scene was built; nothing else.
    own = fetch.np_random
    fetch.np_random = np.random.default_rng(seed)
    try:
        goals = np.array([fetch._sample_goal() for _ in range(samples)])
    finally:
        fetch.np_random = own
    env_id = env.spec.id if env.spec is not None else type(fetch).__name__
    return SceneGeometry(env_id, table, height, obstacles, bounding_rectangle(goals))


@functools.cache
def scene_geometry(env_id: str) -> SceneGeometry:
    """The geometry of a known task's scene: one env built (and closed) per process and task."""
    from dcrl.core.envs.factory import make_env

    env = make_env(env_id)
    try:
        geometry = geometry_of_env(env)
    finally:
        env.close()
    return SceneGeometry(env_id, geometry.table, geometry.table_height, geometry.obstacles, geometry.desired_region)
