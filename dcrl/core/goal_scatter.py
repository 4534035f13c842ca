"""Watch the curriculum move: each epoch's goals in the table's x-y plane, as the paper's Fig. 6 draws them.

A `GoalView` is one epoch: the achieved (hindsight) goals of a sample of its training episodes (blue; those below
the table's surface, an object knocked off the table, apart in orange), the task's desired goals with their region
(purple), the exploration goals the strategy published at the epoch's end (red) and the table and walls (gray).

- `GoalRecorder` (no file I/O, no random generator of the run's) takes every training episode and, at each
  evaluation, closes the epoch into a `GoalView` with the strategy's published state; the table and walls it reads
  once from the task's scene (`dcrl.core.envs.geometry`, one env built, unless given). The serial trainer closes it
  after its test, the curriculum service on every test result it receives.
- `save_goal_view` / `load_goal_views`: `<run_dir>/goals/epoch_<NNNN>.npz`, numpy arrays and scalars only (loadable
  with allow_pickle=False).
- `draw_goal_view` draws one view on a matplotlib axis, `draw_goal_figure` a grid of runs x epochs (Fig. 6), and
  `render_goal_view` an RGB image of one view for TensorBoard (tag `curriculum/goals`, step = env steps).

matplotlib is imported by the drawing functions only, so recording and saving cost nothing to import.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcrl.core.data import CurriculumPayload, CurriculumState, DensityGoals, Episode, GoalCandidates, MatchedTasks
from dcrl.core.envs.geometry import Rectangle, SceneGeometry, check_rectangle, scene_geometry
from dcrl.core.files import atomic_write

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from torch.utils.tensorboard import SummaryWriter

GOAL_VIEW_TAG = "curriculum/goals"
"""The TensorBoard image tag of the goal views."""
GOALS_FOLDER = "goals"
"""A run folder's goal views: `goals/epoch_<NNNN>.npz`."""
GOAL_VIEW_FORMAT = 1

MAX_EPISODES = 200
"""Episodes a view samples at most: 200 x 10 achieved goals, enough to see where an epoch went and few enough to see
each dot (an epoch of the paper preset holds 1600 episodes, of the single-worker preset 100)."""
GOALS_PER_EPISODE = 10
"""Evenly spaced achieved goals of each sampled episode, its first and final ones included (the path and the end)."""
EXPLORATION_GOALS = 100
"""Candidates drawn as MEGA's and OMEGA's exploration goals: the rarest ones, as many as DCRL publishes by default."""

COLORS = {
    "achieved": "tab:blue",
    "below_table": "tab:orange",
    "exploration": "tab:red",
    "desired": "tab:purple",
    "scene": "gray",
}

_VIEW_FILE = re.compile(r"epoch_(\d{4,})\.npz")


def _goals(array: Any, name: str) -> np.ndarray:
    goals = np.asarray(array, dtype=np.float32)
    if goals.ndim != 2 or goals.shape[1] < 2:
        raise ValueError(f"{name} must have shape (N, goal_dim >= 2), got {goals.shape}")
    if not np.isfinite(goals).all():
        raise ValueError(f"{name} holds NaN or infinity; allowed: finite values")
    return goals


@dataclass(frozen=True, eq=False)
class GoalView:
    """The goals of one epoch of one run, in world coordinates (metres), with the scene they lie in."""

    epoch: int
    """1, 2, ...: the evaluation that closed the epoch (metrics.csv's row of that evaluation)."""
    env_steps: int
    """Training env steps at the evaluation."""
    strategy: str
    env_id: str
    achieved_goals: np.ndarray
    """(N, goal_dim) float32: sampled achieved goals of the epoch's training episodes, on or above the table top."""
    below_table_goals: np.ndarray
    """(M, goal_dim) float32: the sampled achieved goals below the table's top surface (off the table)."""
    desired_goals: np.ndarray
    """(D, goal_dim) float32: the task's own goals of the sampled episodes."""
    exploration_goals: np.ndarray
    """(E, goal_dim) float32: the exploration goals the strategy published at the evaluation (none for HER, CHER,
    MEP)."""
    table: Rectangle
    table_height: float
    desired_region: Rectangle
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    """(K, 4) float64: each wall's footprint (x0, x1, y0, y1)."""
    episodes: int = 0
    """Training episodes of the epoch, all of them (the arrays hold a sample of at most `MAX_EPISODES`)."""

    def __post_init__(self) -> None:
        if self.epoch < 1 or self.env_steps < 0 or self.episodes < 0:
            raise ValueError(
                f"a goal view needs epoch >= 1, env_steps >= 0 and episodes >= 0, got epoch {self.epoch}, "
                f"env_steps {self.env_steps}, episodes {self.episodes}"
            )
        for name in ("achieved_goals", "below_table_goals", "desired_goals", "exploration_goals"):
            object.__setattr__(self, name, _goals(getattr(self, name), name))
        object.__setattr__(self, "table", check_rectangle(self.table, "table"))
        object.__setattr__(self, "desired_region", check_rectangle(self.desired_region, "desired_region"))
        obstacles = np.asarray(self.obstacles, dtype=np.float64).reshape(-1, 4)
        for obstacle in obstacles:
            check_rectangle(tuple(obstacle), "obstacle")
        object.__setattr__(self, "obstacles", obstacles)


def published_exploration_goals(payload: CurriculumPayload, count: int = EXPLORATION_GOALS) -> np.ndarray:
    """The goals a strategy's payload offers the actors to explore, as the view draws them in red.

    DCRL: its exploration goals. MEGA and OMEGA: the `count` candidates of lowest density (an actor pursues the
    rarest candidate its critic can still reach: the critic's cut is the actor's, so the rarest are what the
    curriculum proposes; ties keep the published order). HGG: the hindsight goals matched to its tasks.
    HER, CHER and MEP publish none (MEP's mixture ranks replayed episodes, not goals): an empty (0, 3) array.
    """
    match payload:
        case DensityGoals():
            return np.asarray(payload.exploration_goals, dtype=np.float32)
        case GoalCandidates():
            rarest = np.argsort(np.asarray(payload.log_density), kind="stable")[:count]
            return np.asarray(payload.goals, dtype=np.float32)[rarest]
        case MatchedTasks():
            return np.asarray(payload.goals, dtype=np.float32)
        case _:
            return np.zeros((0, 3), dtype=np.float32)


def evenly_spaced_rows(rows: int, count: int) -> np.ndarray:
    """`count` row indices from 0 to rows - 1, evenly spaced, first and last included (all rows if fewer)."""
    if rows <= count:
        return np.arange(rows)
    return np.round(np.linspace(0, rows - 1, count)).astype(int)


class GoalRecorder:
    """The goals of the open epoch, a bounded sample of them, closed into a `GoalView` at each evaluation.

    The sample is systematic, not random, so that a resumed serial run (whose every generator is restored) is not
    touched and the same run gives the same views: episode i of the epoch is kept when i is a multiple of the
    stride, and when more than `max_episodes` are kept the stride doubles and every other kept episode goes. So the
    sample spans the whole epoch evenly, holds between max_episodes / 2 and max_episodes episodes once the epoch
    has that many, and depends only on the order the episodes arrived in. Each kept episode gives
    `goals_per_episode` evenly spaced achieved goals and its desired goal.

    `geometry` None: the task's scene is read at the first close (`dcrl.core.envs.geometry.scene_geometry`, which builds
    one env per process and task).
    """

    def __init__(
        self,
        env_id: str,
        strategy: str,
        geometry: SceneGeometry | None = None,
        max_episodes: int = MAX_EPISODES,
        goals_per_episode: int = GOALS_PER_EPISODE,
        exploration_goals: int = EXPLORATION_GOALS,
    ) -> None:
        if max_episodes < 1 or goals_per_episode < 1 or exploration_goals < 0:
            raise ValueError(
                f"max_episodes and goals_per_episode must be >= 1 and exploration_goals >= 0, got {max_episodes}, "
                f"{goals_per_episode}, {exploration_goals}"
            )
        self.env_id = env_id
        self.strategy = str(strategy)
        self._geometry = geometry
        self.max_episodes = max_episodes
        self.goals_per_episode = goals_per_episode
        self.exploration_goals = exploration_goals
        self.epoch_ends: list[int] = []
        """The env steps of every epoch closed so far (the last ones dropped when a run goes back: `close_epoch`)."""
        self._start_epoch()

    def _start_epoch(self) -> None:
        self.episodes = 0  # episodes of the open epoch, kept or not
        self.stride = 1
        self._achieved: list[np.ndarray] = []  # of the kept episodes, in order: episodes 0, stride, 2 stride, ...
        self._desired: list[np.ndarray] = []

    @property
    def geometry(self) -> SceneGeometry:
        if self._geometry is None:
            self._geometry = scene_geometry(self.env_id)
        return self._geometry

    def prepare(self) -> None:
        """Read the task's scene now if it is not yet known (it costs one env built, about a second)."""
        _ = self.geometry

    @property
    def kept_episodes(self) -> int:
        return len(self._achieved)

    def observe_episode(self, episode: Episode) -> None:
        """Take in one training episode of the open epoch."""
        index = self.episodes
        self.episodes += 1
        if index % self.stride:
            return
        rows = evenly_spaced_rows(len(episode.achieved_goal), self.goals_per_episode)
        self._achieved.append(episode.achieved_goal[rows].astype(np.float32))
        self._desired.append(episode.desired_goal.astype(np.float32))
        if len(self._achieved) > self.max_episodes:
            # Kept episodes are 0, s, 2s, ...; those at multiples of 2s are the even positions.
            self.stride *= 2
            self._achieved = self._achieved[::2]
            self._desired = self._desired[::2]

    def epoch_for(self, env_steps: int) -> int:
        """The number of the epoch that an evaluation at `env_steps` closes: one more than the epochs that closed
        before it. A run that went back (a learner resumed from an earlier checkpoint evaluates an epoch again)
        gets that epoch's number again."""
        return 1 + sum(1 for end in self.epoch_ends if end < env_steps)

    def close_epoch(self, curriculum: CurriculumState, epoch: int, env_steps: int) -> GoalView:
        """The open epoch as a view with the exploration goals `curriculum` publishes; the next epoch starts."""
        goal_dim = 3 if not self._achieved else self._achieved[0].shape[1]
        achieved = np.concatenate(self._achieved) if self._achieved else np.zeros((0, goal_dim), np.float32)
        desired = np.stack(self._desired) if self._desired else np.zeros((0, goal_dim), np.float32)
        geometry = self.geometry
        below = achieved[:, 2] < geometry.table_height if goal_dim > 2 else np.zeros(len(achieved), bool)
        view = GoalView(
            epoch=epoch,
            env_steps=env_steps,
            strategy=self.strategy,
            env_id=self.env_id,
            achieved_goals=achieved[~below],
            below_table_goals=achieved[below],
            desired_goals=desired,
            exploration_goals=published_exploration_goals(curriculum.payload, self.exploration_goals),
            table=geometry.table,
            table_height=geometry.table_height,
            desired_region=geometry.desired_region,
            obstacles=np.array(geometry.obstacles, dtype=np.float64).reshape(-1, 4),
            episodes=self.episodes,
        )
        self.epoch_ends = [end for end in self.epoch_ends if end < env_steps] + [env_steps]
        self._start_epoch()
        return view

    def state_dict(self) -> dict[str, Any]:
        """The open epoch's sample and the closed epochs' env steps: tensors and plain values (weights-only)."""
        import torch

        counts = [len(goals) for goals in self._achieved]
        goal_dim = self._achieved[0].shape[1] if self._achieved else 3
        achieved = np.concatenate(self._achieved) if self._achieved else np.zeros((0, goal_dim), np.float32)
        desired = np.stack(self._desired) if self._desired else np.zeros((0, goal_dim), np.float32)
        return {
            "format": GOAL_VIEW_FORMAT,
            "episodes": self.episodes,
            "stride": self.stride,
            "achieved_counts": list(counts),
            "achieved": torch.from_numpy(achieved.copy()),
            "desired": torch.from_numpy(desired.copy()),
            "epoch_ends": list(self.epoch_ends),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != GOAL_VIEW_FORMAT:
            raise ValueError(f"not a goal recorder state of format {GOAL_VIEW_FORMAT}")
        achieved = np.asarray(state["achieved"].numpy(), dtype=np.float32)
        desired = np.asarray(state["desired"].numpy(), dtype=np.float32)
        counts = [int(n) for n in state["achieved_counts"]]
        if sum(counts) != len(achieved) or len(counts) != len(desired):
            raise ValueError(
                f"goal recorder state holds {len(achieved)} achieved goals in {len(counts)} episodes (counts sum "
                f"{sum(counts)}) and {len(desired)} desired goals; allowed: one desired goal per episode"
            )
        self._start_epoch()
        self.episodes = int(state["episodes"])
        self.stride = int(state["stride"])
        self._achieved = np.split(achieved, np.cumsum(counts)[:-1]) if counts else []
        self._desired = list(desired)
        self.epoch_ends = [int(end) for end in state["epoch_ends"]]


# --- files -------------------------------------------------------------------------------------------------------


def goal_view_path(run_dir: Path, epoch: int) -> Path:
    return Path(run_dir) / GOALS_FOLDER / f"epoch_{epoch:04d}.npz"


def save_goal_view(view: GoalView, run_dir: Path) -> Path:
    """Write `view` as `<run_dir>/goals/epoch_<NNNN>.npz` (replacing that epoch's file whole); its path."""
    path = goal_view_path(run_dir, view.epoch)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as handle:
        np.savez(
            handle,
            format=np.int64(GOAL_VIEW_FORMAT),
            epoch=np.int64(view.epoch),
            env_steps=np.int64(view.env_steps),
            episodes=np.int64(view.episodes),
            strategy=np.str_(view.strategy),
            env_id=np.str_(view.env_id),
            achieved_goals=view.achieved_goals,
            below_table_goals=view.below_table_goals,
            desired_goals=view.desired_goals,
            exploration_goals=view.exploration_goals,
            table=np.array(view.table, dtype=np.float64),
            table_height=np.float64(view.table_height),
            desired_region=np.array(view.desired_region, dtype=np.float64),
            obstacles=view.obstacles,
        )
    return path


def load_goal_view(path: Path) -> GoalView:
    """One view file written by `save_goal_view` (read without unpickling)."""
    with np.load(path, allow_pickle=False) as arrays:
        if "format" not in arrays or int(arrays["format"]) != GOAL_VIEW_FORMAT:
            raise ValueError(f"{path} is not a goal view of format {GOAL_VIEW_FORMAT}")
        return GoalView(
            epoch=int(arrays["epoch"]),
            env_steps=int(arrays["env_steps"]),
            strategy=str(arrays["strategy"]),
            env_id=str(arrays["env_id"]),
            achieved_goals=arrays["achieved_goals"],
            below_table_goals=arrays["below_table_goals"],
            desired_goals=arrays["desired_goals"],
            exploration_goals=arrays["exploration_goals"],
            table=tuple(arrays["table"].tolist()),  # type: ignore[arg-type]
            table_height=float(arrays["table_height"]),
            desired_region=tuple(arrays["desired_region"].tolist()),  # type: ignore[arg-type]
            obstacles=arrays["obstacles"],
            episodes=int(arrays["episodes"]),
        )


def goal_view_files(run_dir: Path) -> list[Path]:
    """The view files of a run folder, by epoch (none when it has no goals/ folder)."""
    folder = Path(run_dir) / GOALS_FOLDER
    files = [p for p in folder.glob("epoch_*.npz") if _VIEW_FILE.fullmatch(p.name)] if folder.is_dir() else []
    return sorted(files, key=lambda p: int(_VIEW_FILE.fullmatch(p.name).group(1)))  # type: ignore[union-attr]


def load_goal_views(run_dir: Path) -> list[GoalView]:
    """Every goal view of a run folder, by epoch ([] when it has none)."""
    return [load_goal_view(path) for path in goal_view_files(run_dir)]


def prune_goal_views(run_dir: Path, after_env_steps: int) -> list[Path]:
    """Remove the views of epochs evaluated after `after_env_steps` (a run resumed from a checkpoint taken there
    does them again, as metrics.csv drops their rows); the removed files."""
    removed = []
    for path in goal_view_files(run_dir):
        with np.load(path, allow_pickle=False) as arrays:
            later = "env_steps" in arrays and int(arrays["env_steps"]) > after_env_steps
        if later:
            path.unlink()
            removed.append(path)
    return removed


# --- drawing -----------------------------------------------------------------------------------------------------


def _limits(view: GoalView, margin: float = 0.05) -> tuple[float, float, float, float]:
    """The table, the region and every goal, with a margin: goals off the table stay in the picture."""
    rectangles = np.array([view.table, view.desired_region, *view.obstacles], dtype=np.float64)
    goals = [g[:, :2] for g in (view.achieved_goals, view.below_table_goals, view.exploration_goals) if len(g)]
    low = rectangles[:, [0, 2]].min(axis=0)
    high = rectangles[:, [1, 3]].max(axis=0)
    if goals:
        points = np.concatenate(goals)
        low, high = np.minimum(low, points.min(axis=0)), np.maximum(high, points.max(axis=0))
    return low[0] - margin, high[0] + margin, low[1] - margin, high[1] + margin


def _rectangle_patch(rectangle: tuple[float, ...], **style: Any) -> Any:
    from matplotlib.patches import Rectangle as RectanglePatch

    x0, x1, y0, y1 = rectangle
    return RectanglePatch((x0, y0), x1 - x0, y1 - y0, **style)


def draw_goal_view(view: GoalView, ax: Axes, title: str | None = None) -> None:
    """One view on `ax`, in the table's x-y plane (metres, equal aspect): the table outline and walls in gray, the
    desired region shaded purple (with the sampled desired goals), achieved goals blue, those below the table
    orange, exploration goals red on top. `title` None: the epoch and its env steps."""
    ax.add_patch(_rectangle_patch(view.desired_region, facecolor=COLORS["desired"], alpha=0.2, edgecolor="none"))
    ax.add_patch(_rectangle_patch(view.table, fill=False, edgecolor=COLORS["scene"], linewidth=1.5))
    for obstacle in view.obstacles:
        ax.add_patch(_rectangle_patch(tuple(obstacle), facecolor=COLORS["scene"], edgecolor="none", alpha=0.8))
    layers = [
        (view.desired_goals, COLORS["desired"], 3, 0.35),
        (view.achieved_goals, COLORS["achieved"], 4, 0.5),
        (view.below_table_goals, COLORS["below_table"], 5, 0.7),
        (view.exploration_goals, COLORS["exploration"], 9, 0.9),
    ]
    for goals, color, size, alpha in layers:
        if len(goals):
            ax.scatter(goals[:, 0], goals[:, 1], s=size, c=color, alpha=alpha, linewidths=0)
    x0, x1, y0, y1 = _limits(view)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_title(f"epoch {view.epoch}, {view.env_steps:,} steps" if title is None else title, fontsize=9)


def _legend_handles() -> list[Any]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    def dot(color: str, label: str) -> Line2D:
        return Line2D([], [], linestyle="none", marker="o", markersize=5, color=color, label=label)

    return [
        dot(COLORS["achieved"], "hindsight (achieved) goal"),
        dot(COLORS["exploration"], "exploration goal"),
        dot(COLORS["below_table"], "below the table"),
        Patch(facecolor=COLORS["desired"], alpha=0.3, label="desired goals"),
        Patch(facecolor="none", edgecolor=COLORS["scene"], label="table (walls filled)"),
    ]


def load_renderer() -> None:
    """Import what `render_goal_view` draws with (seconds on a busy machine), for a service to do at start-up rather
    than at its first evaluation, while episodes keep arriving."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
    from matplotlib.figure import Figure  # noqa: F401


def render_goal_view(view: GoalView, size_inches: float = 4.8, dpi: int = 100) -> np.ndarray:
    """One view drawn as an RGB image, (H, W, 3) uint8, for TensorBoard (`add_image(..., dataformats="HWC")`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(size_inches, size_inches + 0.6), dpi=dpi, layout="constrained")
    canvas = FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    draw_goal_view(view, ax, title=f"{view.env_id} ({view.strategy}), epoch {view.epoch}, {view.env_steps:,} steps")
    figure.legend(handles=_legend_handles(), loc="outside lower center", ncols=2, fontsize=7, frameon=False)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def draw_goal_figure(run_dirs: dict[str, Path], epochs: list[int]) -> Figure:
    """The paper's Fig. 6 for these runs: one row per label (e.g. a method), one column per epoch.

    Every run must hold a view of every epoch; otherwise a ValueError names the run and the epochs it has.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not run_dirs or not epochs:
        raise ValueError(f"need at least one run and one epoch, got runs {list(run_dirs)} and epochs {epochs}")
    rows: list[tuple[str, list[GoalView]]] = []
    for label, run_dir in run_dirs.items():
        views = {view.epoch: view for view in load_goal_views(Path(run_dir))}
        missing = [epoch for epoch in epochs if epoch not in views]
        if missing:
            has = ", ".join(str(epoch) for epoch in sorted(views)) or "none"
            raise ValueError(
                f"run {label!r} ({run_dir}) has no goal view of epoch {', '.join(map(str, missing))}; "
                f"the epochs it has: {has} (files {GOALS_FOLDER}/epoch_NNNN.npz)"
            )
        rows.append((label, [views[epoch] for epoch in epochs]))
    figure = Figure(figsize=(2.8 * len(epochs), 2.8 * len(rows) + 0.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(rows), len(epochs), squeeze=False)
    for row, (label, row_views) in enumerate(rows):
        for column, view in enumerate(row_views):
            ax = axes[row, column]
            draw_goal_view(view, ax)
            if column == 0:
                ax.set_ylabel(label, fontsize=10)
    # As many legend columns as the figure's width holds (about 1.6 inches each), so the legend is never cut.
    columns = max(1, min(5, int(2.8 * len(epochs) / 1.6)))
    figure.legend(handles=_legend_handles(), loc="outside lower center", ncols=columns, fontsize=8, frameon=False)
    return figure


def write_goal_view(view: GoalView, run_dir: Path, writer: SummaryWriter | None) -> Path:
    """Save `view` into the run folder and, with a writer, add its image (tag `curriculum/goals`, step = env
    steps); the file's path."""
    path = save_goal_view(view, run_dir)
    if writer is not None:
        writer.add_image(GOAL_VIEW_TAG, render_goal_view(view), global_step=view.env_steps, dataformats="HWC")
        writer.flush()
    return path
