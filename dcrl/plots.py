"""Learning-curve figures from run folders, in the paper's style: mean test success with its standard error.

Runs are grouped by a label (strategy and ranking, plus any ablation switched off, read from each run's
config.json), and each group's seeds are averaged at the env steps they share (Fig. 3 of the paper: "the solid line
indicates the average success rate and the shaded area is the standard error over 5 different random seeds").
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcrl.config import RunConfig, Strategy
from dcrl.presets import preset_settings
from dcrl.runs import read_metrics


@dataclass(frozen=True)
class Curve:
    label: str
    env_steps: np.ndarray  # (S,)
    mean: np.ndarray  # (S,)
    standard_error: np.ndarray  # (S,): zero where only one seed has the point
    seeds: int


def run_label(config: RunConfig) -> str:
    """What distinguishes one method from another: "her", "dcrl-entropy", "dcrl-entropy w/o GE", ..."""
    curriculum = config.curriculum
    if curriculum.strategy is Strategy.HER:
        return "her"
    label = f"dcrl-{curriculum.ranking.value}"
    off = [
        name
        for name, on in (
            ("GE", curriculum.goal_exploration),
            ("GA", curriculum.goal_augmentation),
            ("TA", curriculum.transition_augmentation),
        )
        if not on
    ]
    return label + (f" w/o {'+'.join(off)}" if off else "")


def aggregate(curves_by_seed: list[list[tuple[int, float]]], label: str) -> Curve:
    """Mean and standard error across seeds at each env step that every seed reached."""
    common = sorted(set.intersection(*(set(step for step, _ in curve) for curve in curves_by_seed)))
    table = np.array([[dict(curve)[step] for step in common] for curve in curves_by_seed], dtype=np.float64)
    seeds = table.shape[0]
    mean = table.mean(axis=0)
    error = table.std(axis=0, ddof=1) / np.sqrt(seeds) if seeds > 1 else np.zeros_like(mean)
    return Curve(label, np.array(common), mean, error, seeds)


def load_curves(run_dirs: list[Path]) -> list[Curve]:
    groups: dict[str, list[list[tuple[int, float]]]] = {}
    for run_dir in run_dirs:
        config = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        rows = read_metrics(run_dir)
        if rows:
            groups.setdefault(run_label(config), []).append(
                [(int(row["env_steps"]), row["test_success"]) for row in rows]
            )
    return [aggregate(curves, label) for label, curves in sorted(groups.items())]


def preset_epoch_env_steps(run_dirs: list[Path]) -> int:
    """The env steps of one epoch of the runs' preset (the paper's: 1,600 episodes = 80,000 env steps).

    The runs may have been tested more often than once an epoch (`--eval-every`); their epoch is the preset's.
    """
    epochs = set()
    for run_dir in run_dirs:
        config = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        epochs.add(int(preset_settings(config.preset, config.env_id)["schedule"]["eval_every_env_steps"]))
    if len(epochs) != 1:
        raise ValueError(f"the runs come from presets with different epochs ({sorted(epochs)} env steps)")
    return epochs.pop()


def plot_curves(curves: list[Curve], title: str, out: Path, epoch_env_steps: int | None = None) -> None:
    """A PNG or PDF (by `out`'s suffix) of the curves; needs matplotlib (`pip install -e '.[plot]'`).

    With `epoch_env_steps` the x axis counts epochs of that many env steps, as the paper's figures do.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(5.0, 3.6))
    for curve in curves:
        x = curve.env_steps / epoch_env_steps if epoch_env_steps else curve.env_steps
        line = axes.plot(x, curve.mean, label=f"{curve.label} ({curve.seeds} seeds)")[0]
        axes.fill_between(
            x,
            curve.mean - curve.standard_error,
            curve.mean + curve.standard_error,
            color=line.get_color(),
            alpha=0.25,
            linewidth=0,
        )
    axes.set_title(title)
    axes.set_xlabel(f"epoch ({epoch_env_steps:,d} env steps)" if epoch_env_steps else "env steps")
    axes.set_ylabel("test success rate")
    axes.set_ylim(-0.02, 1.02)
    axes.grid(alpha=0.3)
    axes.legend(loc="upper left", fontsize="small")
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=150)
    plt.close(figure)
