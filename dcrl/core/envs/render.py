"""Render a picture of each of the paper's tasks (Section V.A) to a PNG, with MuJoCo's offscreen renderer.

    MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa python -m dcrl.core.envs.render            # writes docs/images/*.png

Without a GPU, OSMesa renders in software (`apt-get install -y libosmesa6`); where a GPU exists, MUJOCO_GL=egl is the
fast path. MUJOCO_GL defaults to osmesa here. Each picture is the scene just after a seeded reset, with the goal
drawn as gymnasium-robotics' red target sphere.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

from dcrl.core.envs.paper import ENV_CLASSES  # importing it registers the dcrl/ ids with gymnasium

PAPER_TASK_IDS = tuple(ENV_CLASSES)
DEFAULT_OUTPUT_DIR = Path("docs/images")
DEFAULT_WIDTH = 480
DEFAULT_HEIGHT = 360


def image_name(env_id: str) -> str:
    """`dcrl/FetchPushObstacle-v0` -> `FetchPushObstacle.png`."""
    name = env_id.split("/")[-1].rsplit("-v", 1)[0]
    return f"{name}.png"


def render_task(env_id: str, width: int, height: int, seed: int) -> np.ndarray:
    """One RGB frame (height x width x 3, uint8) of the task right after `reset(seed=seed)`."""
    env = gym.make(env_id, render_mode="rgb_array", width=width, height=height)
    try:
        env.reset(seed=seed)
        frame = env.render()
    finally:
        env.close()
    if not isinstance(frame, np.ndarray) or frame.shape != (height, width, 3):
        raise RuntimeError(f"{env_id}: render returned {type(frame).__name__} instead of a {height}x{width} RGB frame")
    return frame.astype(np.uint8)


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image (H x W x 3) as PNG, with Pillow."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 uint8 array, got {rgb.dtype} {rgb.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb, mode="RGB").save(path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUTPUT_DIR, help="folder for the PNGs")
    parser.add_argument("--width", type=int, default=DEFAULT_WIDTH)
    parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT)
    parser.add_argument("--seed", type=int, default=0, help="reset seed: which start and goal are drawn")
    parser.add_argument("--env", action="append", choices=PAPER_TASK_IDS, help="one task (repeatable); default all")
    args = parser.parse_args(argv)

    # Read when the first renderer is made (gymnasium's MujocoRenderer picks the backend, mujoco.osmesa checks
    # PYOPENGL_PLATFORM), not when mujoco or gymnasium is imported: setting them here is early enough.
    backend = os.environ.setdefault("MUJOCO_GL", "osmesa")
    if backend in ("osmesa", "egl"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)

    for env_id in args.env or PAPER_TASK_IDS:
        path = args.out / image_name(env_id)
        write_png(path, render_task(env_id, args.width, args.height, args.seed))
        print(f"{env_id} -> {path}")


if __name__ == "__main__":
    main()
