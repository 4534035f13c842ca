"""The commands that look at what runs produced: `dcrl play` plays a run's policy, `dcrl plot` draws run folders'
learning curves."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dcrl.app.cli.shared_options import fail


def play_command(
    run_dir: Annotated[Path, typer.Argument(help="Run folder (config.json and checkpoints/).")],
    episodes: Annotated[
        int | None, typer.Option("--episodes", min=1, help="Episodes to play. Default: the run's eval_episodes.")
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--checkpoint",
            help="Checkpoint file: a run's resume.pt, learner-resume.pt or step_<env_steps>.pt. "
            "Default: the run folder's newest, by env steps.",
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            "--seed",
            min=0,
            help="Seed of the episodes' env, seeded as the run's evaluation env. Default: the run's seed, which "
            "replays the task goals of the run's first evaluation (a run evaluated once, played from its final "
            "checkpoint with its eval_episodes, shows the test success its metrics.csv recorded; later "
            "evaluations continued that env's stream and are not replayed).",
        ),
    ] = None,
    goal: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--goal", help="Pursue this goal X Y Z (metres) in every episode instead of the task's."),
    ] = None,
    video: Annotated[
        Path | None,
        typer.Option(
            "--video",
            help="Also record the episodes into this .mp4 (H.264), one file, episode after episode: T+1 frames for "
            "an episode of T steps (its reset, then each step; 51 for a 50-step episode). The episodes and their "
            "successes are those played without --video. Renders offscreen with MUJOCO_GL if set, else EGL, else "
            "OSMesa.",
        ),
    ] = None,
    video_size: Annotated[
        tuple[int, int],
        typer.Option("--video-size", help="Frame width and height W H of the video, in pixels, both even."),
    ] = (480, 360),
    fps: Annotated[
        float | None,
        typer.Option("--fps", help="Video frame rate, > 0. Default: the env's, real time (25 for Fetch)."),
    ] = None,
) -> None:
    """Play a run's deterministic policy on its task: each episode's success, then the success rate; with --video,
    record the episodes into an mp4."""
    import numpy as np

    from dcrl.app.play import PlayError, RecordedVideo, Video, load_policy, newest_checkpoint, play, select_gl_backend
    from dcrl.core.data import Episode

    recording: Video | None = None
    backend = ""
    try:
        if video is not None:
            recording = Video(video, *video_size, fps=fps)
            backend = select_gl_backend()  # before anything imports mujoco, which reads MUJOCO_GL once
        config, policy = load_policy(run_dir, checkpoint)
        played = checkpoint if checkpoint is not None else newest_checkpoint(run_dir)
    except PlayError as error:
        raise fail(str(error)) from None
    count = episodes if episodes is not None else config.schedule.eval_episodes
    seed = config.seed if seed is None else seed
    typer.echo(f"playing {played} on {config.env_id}, seed {seed}")
    width = len(str(count))

    def report(index: int, episode: Episode) -> None:
        distance = float(np.linalg.norm(episode.achieved_goal[-1] - episode.goal))
        goal_text = " ".join(f"{x:.3f}" for x in episode.goal)
        typer.echo(
            f"episode {index + 1:>{width}}/{count}: {'success' if episode.success else 'failure'}  "
            f"goal {goal_text}  final distance {distance:.3f}"
        )

    def report_video(written: RecordedVideo) -> None:
        typer.echo(
            f"video {written.path}: {written.frames} frames, {written.width}x{written.height} at {written.fps:g} fps, "
            f"rendered with {backend}"
        )

    try:
        successes = play(config, policy, count, seed, goal, on_episode=report, video=recording, on_video=report_video)
    except ValueError as error:
        raise fail(str(error)) from None
    typer.echo(f"success rate {sum(successes) / count:.2f} ({sum(successes)}/{count}) on {config.env_id}")


def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run folders (each with config.json and metrics.csv).")],
    out: Annotated[Path, typer.Option("--out", help="Figure file: .png or .pdf.")] = Path("curves.png"),
    title: Annotated[str, typer.Option(help="Figure title; default the task id (one panel per task).")] = "",
    epochs: Annotated[
        bool, typer.Option("--epochs", help="x axis in epochs of the runs' preset (the paper's: 80,000 env steps).")
    ] = False,
    merge_settings: Annotated[
        bool,
        typer.Option(
            "--merge-settings",
            help="Average runs of one task and strategy across their settings too (default: a curve per settings).",
        ),
    ] = False,
    skip_empty: Annotated[
        bool,
        typer.Option("--skip-empty", help="Leave out runs without test results (default: refuse them) and list them."),
    ] = False,
    metric: Annotated[
        str,
        typer.Option(
            "--metric",
            help="The metrics.csv column to draw: test_success, mean_q, critic_loss, actor_loss or train_success. "
            "Default: test_success.",
            show_default=False,
        ),
    ] = "test_success",
) -> None:
    """Plot learning curves of run folders: mean test success (or --metric) +- standard error across seeds.

    One curve per task, strategy and settings (runs that differ only by seed), one panel per task; prints what each
    curve grouped. Runs of different settings are never averaged unless --merge-settings.
    """
    from dcrl.app.plots.curves import curves_from_runs, describe, preset_epoch_env_steps
    from dcrl.app.plots.figure import plot_curves
    from dcrl.app.plots.grouping import EmptyRunError, read_run

    not_runs = [str(d) for d in run_dirs if not (d / "config.json").is_file()]
    if not_runs:
        raise fail(f"not run folders (no config.json): {', '.join(not_runs)}")
    runs, empty = [], []
    for run_dir in run_dirs:
        try:
            runs.append(read_run(run_dir, metric))
        except EmptyRunError:
            empty.append(str(run_dir))
        except ValueError as error:
            raise fail(str(error)) from None
    if empty and not runs:
        raise fail(f"no run has test results (empty or missing metrics.csv): {', '.join(empty)}")
    if empty and not skip_empty:
        raise fail(
            f"runs without test results (empty or missing metrics.csv): {', '.join(empty)}; "
            "--skip-empty plots the others"
        )
    try:
        curves = curves_from_runs(runs, merge_settings)
        epoch_env_steps = preset_epoch_env_steps([run.folder for run in runs]) if epochs else None
    except ValueError as error:
        raise fail(str(error)) from None
    if empty:
        typer.echo(f"skipped (no test results): {', '.join(empty)}")
    if merge_settings:
        typer.echo("--merge-settings: runs of one task and strategy are averaged across their settings")
    for curve in curves:
        typer.echo(describe(curve))
    plot_curves(curves, title, out, epoch_env_steps, metric)
    typer.echo(f"wrote {out}")
