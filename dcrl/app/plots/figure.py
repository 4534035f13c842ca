"""The figure of curves: one panel per task, each curve its mean and a band of one standard error, written as PNG
or PDF; matplotlib is imported only when a figure is drawn."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from dcrl.app.plots.curves import Curve
from dcrl.app.plots.grouping import METRICS

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# A curve with fewer env-step points than this is drawn with markers (a single point draws no line at all).
MIN_POINTS_WITHOUT_MARKERS = 3


def panels(curves: Sequence[Curve], task_order: Sequence[str] | None = None) -> list[tuple[str, list[Curve]]]:
    """The curves by task, one panel each: tasks in `task_order` (then any others, sorted), else in sorted order."""
    by_task: dict[str, list[Curve]] = {}
    for curve in curves:
        by_task.setdefault(curve.env_id, []).append(curve)
    order = list(dict.fromkeys(task_order or ()))
    rank = {task: index for index, task in enumerate(order)}
    return sorted(by_task.items(), key=lambda item: (rank.get(item[0], len(rank)), item[0]))


def marker_for(curve: Curve) -> str | None:
    """A marker for a curve with few points (a single point draws no line at all), none for a longer one."""
    return "o" if len(curve.env_steps) < MIN_POINTS_WITHOUT_MARKERS else None


def legend_label(curve: Curve) -> str:
    seeds = f"{len(curve.seeds)} seed" + ("s" if len(curve.seeds) != 1 else "")
    runs = f", {len(curve.folders)} runs" if len(curve.folders) != len(curve.seeds) else ""
    return f"{curve.label} ({seeds}{runs})"


def draw_curves(
    curves: Sequence[Curve],
    title: str = "",
    epoch_env_steps: int | None = None,
    task_order: Sequence[str] | None = None,
    colors: Mapping[str, str] | None = None,
    metric: str = "test_success",
) -> Figure:
    """The figure of the curves: one panel per task, each curve its mean and a band of +- one standard error.

    A curve with fewer than `MIN_POINTS_WITHOUT_MARKERS` points is drawn with markers and error bars instead of a
    band (a band over one point has no width). With one panel, `title` (default the task) titles it; with several,
    each panel is titled by its task and `title`, if any, titles the figure. With `epoch_env_steps` the x axis counts
    epochs of that many env steps, as the paper's figures do. Panels follow `task_order` (`panels`); `colors` gives
    a curve's colour by its label, so that one method has one colour in every panel even where another method has
    no curve (without it, each panel takes matplotlib's colour cycle from its first curve).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    by_task = panels(curves, task_order)
    figure, grid = plt.subplots(1, len(by_task), figsize=(5.0 * len(by_task), 3.6), sharey=True, squeeze=False)
    for axes, (env_id, panel) in zip(grid[0], by_task, strict=True):
        for curve in panel:
            x = curve.env_steps / epoch_env_steps if epoch_env_steps else curve.env_steps
            marker = marker_for(curve)
            color = (colors or {}).get(curve.label)
            if marker is None:
                line = axes.plot(x, curve.mean, label=legend_label(curve), color=color)[0]
                axes.fill_between(
                    x,
                    curve.mean - curve.standard_error,
                    curve.mean + curve.standard_error,
                    color=line.get_color(),
                    alpha=0.25,
                    linewidth=0,
                )
            else:
                axes.errorbar(
                    x,
                    curve.mean,
                    yerr=curve.standard_error,
                    marker=marker,
                    markersize=4,
                    capsize=3,
                    label=legend_label(curve),
                    color=color,
                )
        axes.set_title(title if title and len(by_task) == 1 else env_id)
        axes.set_xlabel(f"epoch ({epoch_env_steps:,d} env steps)" if epoch_env_steps else "env steps")
        if not epoch_env_steps:  # 1,000,000 as "1M", 400,000 as "400k": whole numbers of env steps overlap
            axes.xaxis.set_major_formatter(FuncFormatter(lambda value, _position: short_count(value)))
        if metric.endswith("success"):
            axes.set_ylim(-0.02, 1.02)
        axes.grid(alpha=0.3)
        axes.legend(loc="upper left", fontsize="small")
    grid[0][0].set_ylabel(f"{METRICS[metric]} (mean ± s.e.)")
    if title and len(by_task) > 1:
        figure.suptitle(title)
    figure.tight_layout()
    return figure


def short_count(value: float) -> str:
    """A count for an axis tick: 0, 500, 20k, 400k, 1M, 1.5M."""
    for size, suffix in ((1_000_000, "M"), (1_000, "k")):
        if abs(value) >= size:
            return f"{value / size:g}{suffix}"
    return f"{value:g}"


def plot_curves(
    curves: Sequence[Curve], title: str, out: Path, epoch_env_steps: int | None = None, metric: str = "test_success"
) -> None:
    """A PNG or PDF (by `out`'s suffix) of `draw_curves`."""
    figure = draw_curves(curves, title, epoch_env_steps, metric=metric)
    import matplotlib.pyplot as plt  # after draw_curves chose the Agg backend

    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=150)
    plt.close(figure)


def save_figure(figure: Figure, out: Path, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """`figure` as one file per format, `out` with each format's suffix (`fig3` -> fig3.png, fig3.pdf); then closed.

    PNG to look at, PDF (vector) for a paper: the same drawing, so they never disagree.
    """
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        for suffix in formats:
            path = out.with_name(f"{out.name}.{suffix}")
            figure.savefig(path, dpi=150)
            written.append(path)
    finally:
        plt.close(figure)
    return written
