"""The goal scatter (the paper's Fig. 6 for every epoch): the recorder's sample, the exploration goals of each
strategy's payload, the view files, the drawings, the scene geometry, the TensorBoard images and update windows,
and both ways a run writes them (the serial trainer, the curriculum service)."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dcrl.app.serial import SerialTrainer
from dcrl.core import data
from dcrl.core.config import RunConfig, Strategy
from dcrl.core.data import CurriculumState, DensityGoals, Episode, GoalCandidates, MatchedTasks
from dcrl.core.envs import make_env
from dcrl.core.envs.geometry import SceneGeometry, bounding_rectangle, box_extent, scene_geometry
from dcrl.core.goal_scatter import (
    GOAL_VIEW_TAG,
    GoalRecorder,
    GoalView,
    draw_goal_figure,
    evenly_spaced_rows,
    goal_view_path,
    load_goal_view,
    load_goal_views,
    prune_goal_views,
    published_exploration_goals,
    render_goal_view,
    save_goal_view,
)
from dcrl.core.metrics import UpdateWindow, UpdateWindowTally
from dcrl.core.runs import RunFolder, read_metrics
from dcrl.services.curriculum.service import CurriculumService
from dcrl.services.runtime import LatestSlot, Rejections

from .harness import Monitor, ProcessOwner, Services, reproducible_reach, single_worker, wait_until

TABLE = (1.05, 1.55, 0.4, 1.1)
HEIGHT = 0.4
GEOMETRY = SceneGeometry("FetchPush-v4", TABLE, HEIGHT, ((1.23, 1.27, 0.41, 0.69),), (1.2, 1.5, 0.6, 0.9))


def episode(index: float, steps: int = 4, z: float = 0.425, desired: float | None = None) -> Episode:
    """An episode whose achieved goals are (index, t, z) at step t and whose desired goal is (index, -1, z): its
    goals say which episode and which step they come from."""
    t = np.arange(steps + 1, dtype=np.float32)
    achieved = np.stack([np.full(steps + 1, index), t, np.full(steps + 1, z)], axis=1).astype(np.float32)
    goal = np.array([index if desired is None else desired, -1.0, z], dtype=np.float32)
    return Episode(
        observation=np.zeros((steps + 1, 10), np.float32),
        achieved_goal=achieved,
        action=np.zeros((steps, 4), np.float32),
        goal=goal,
        desired_goal=goal.copy(),
        success=False,
        exploration=False,
        policy_version=1,
    )


def recorder(**changes) -> GoalRecorder:
    settings_ = {"env_id": "FetchPush-v4", "strategy": "dcrl", "geometry": GEOMETRY, **changes}
    return GoalRecorder(**settings_)


NO_GOALS = CurriculumState(version=0, epsilon=0.0, test_success=0.0)


# --- the sample ----------------------------------------------------------------------------------------------------


def test_evenly_spaced_rows_keep_the_first_and_the_final_step():
    np.testing.assert_array_equal(evenly_spaced_rows(5, 3), [0, 2, 4])
    np.testing.assert_array_equal(evenly_spaced_rows(51, 10), np.round(np.linspace(0, 50, 10)))
    np.testing.assert_array_equal(evenly_spaced_rows(3, 10), [0, 1, 2])  # fewer rows than asked: every one


def test_the_sample_of_ten_episodes_with_room_for_four_is_every_fourth():
    goals = recorder(max_episodes=4, goals_per_episode=3)
    for index in range(10):
        goals.observe_episode(episode(index))
    # Kept 0..4, then 5 > 4 halves to 0, 2, 4; 6 makes 4 again; 8 makes 5 and halves to 0, 4, 8.
    view = goals.close_epoch(NO_GOALS, 1, 500)
    assert view.episodes == 10
    np.testing.assert_array_equal(view.desired_goals[:, 0], [0, 4, 8])
    # Each kept episode's steps 0, 2 and 4 (evenly spaced, first and final included), in arrival order.
    np.testing.assert_array_equal(view.achieved_goals[:, :2], [[i, t] for i in (0, 4, 8) for t in (0, 2, 4)])


def reference_kept(episodes: int, max_episodes: int) -> list[int]:
    """The systematic sample written plainly: the smallest power-of-two stride that keeps at most max_episodes."""
    stride = 1
    while len(range(0, episodes, stride)) > max_episodes:
        stride *= 2
    return list(range(0, episodes, stride))


@settings(max_examples=60, deadline=None)
@given(episodes=st.integers(0, 300), max_episodes=st.integers(1, 40))
def test_the_sample_is_bounded_spans_the_epoch_and_is_the_reference_sample(episodes, max_episodes):
    goals = recorder(max_episodes=max_episodes, goals_per_episode=2)
    for index in range(episodes):
        goals.observe_episode(episode(index))
    view = goals.close_epoch(NO_GOALS, 1, 0)
    kept = [int(x) for x in view.desired_goals[:, 0]]
    assert kept == reference_kept(episodes, max_episodes)
    assert len(kept) <= max_episodes
    if episodes >= max_episodes:
        assert len(kept) > max_episodes // 2  # halving never leaves less than half the room used
    assert len(view.achieved_goals) == 2 * len(kept)


def test_one_stream_of_episodes_gives_one_view_and_the_next_epoch_starts_empty():
    first, second = recorder(max_episodes=8), recorder(max_episodes=8)
    for index in range(30):
        first.observe_episode(episode(index))
        second.observe_episode(episode(index))
    a, b = first.close_epoch(NO_GOALS, 1, 100), second.close_epoch(NO_GOALS, 1, 100)
    for name in ("achieved_goals", "below_table_goals", "desired_goals", "exploration_goals"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    empty = first.close_epoch(NO_GOALS, 2, 200)
    assert empty.episodes == 0 and empty.achieved_goals.shape == (0, 3) and empty.desired_goals.shape == (0, 3)


def test_achieved_goals_below_the_table_top_are_drawn_apart():
    goals = recorder(goals_per_episode=2)
    goals.observe_episode(episode(1, steps=1, z=0.425))  # resting on the table: the block's centre is above it
    goals.observe_episode(episode(2, steps=1, z=HEIGHT))  # exactly at the surface: not below
    goals.observe_episode(episode(3, steps=1, z=0.02))  # on the floor
    view = goals.close_epoch(NO_GOALS, 1, 150)
    np.testing.assert_array_equal(view.achieved_goals[:, 0], [1, 1, 2, 2])
    np.testing.assert_array_equal(view.below_table_goals[:, 0], [3, 3])
    np.testing.assert_array_equal(view.desired_goals[:, 0], [1, 2, 3])  # desired goals are never split


def test_the_recorder_state_resumes_the_open_epoch_whole_through_a_weights_only_checkpoint():
    whole, cut = recorder(max_episodes=6), recorder(max_episodes=6)
    for index in range(20):
        whole.observe_episode(episode(index))
    whole.close_epoch(NO_GOALS, 1, 100)
    for index in range(20):
        cut.observe_episode(episode(index))
    cut.close_epoch(NO_GOALS, 1, 100)
    for index in range(13):
        whole.observe_episode(episode(100 + index))
        cut.observe_episode(episode(100 + index))
    buffer = io.BytesIO()
    torch.save(cut.state_dict(), buffer)
    buffer.seek(0)
    resumed = recorder(max_episodes=6)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    for index in range(13, 40):
        whole.observe_episode(episode(100 + index))
        resumed.observe_episode(episode(100 + index))
    a, b = whole.close_epoch(NO_GOALS, 2, 200), resumed.close_epoch(NO_GOALS, 2, 200)
    assert a.episodes == b.episodes == 40
    np.testing.assert_array_equal(a.achieved_goals, b.achieved_goals)
    np.testing.assert_array_equal(a.desired_goals, b.desired_goals)
    assert resumed.epoch_ends == whole.epoch_ends == [100, 200]


def test_epochs_are_numbered_by_the_evaluations_before_them_and_a_run_that_went_back_numbers_again():
    goals = recorder()
    assert [goals.epoch_for(100)] == [1]
    for steps in (100, 200, 300):
        goals.close_epoch(NO_GOALS, goals.epoch_for(steps), steps)
    assert goals.epoch_for(400) == 4
    # A learner resumed from its checkpoint at 200 evaluates 300 again: epoch 3 again, and 300 is replaced.
    assert goals.epoch_for(300) == 3
    goals.close_epoch(NO_GOALS, 3, 300)
    assert goals.epoch_ends == [100, 200, 300]
    goals.close_epoch(NO_GOALS, goals.epoch_for(250), 250)  # an off-grid end of an extended budget
    assert goals.epoch_ends == [100, 200, 250]


# --- exploration goals of each payload ------------------------------------------------------------------------------


def test_each_payload_publishes_its_own_exploration_goals():
    goals = np.arange(12, dtype=np.float32).reshape(4, 3)
    density = DensityGoals(exploration_goals=goals[:2], augmentation_goals=goals)
    np.testing.assert_array_equal(published_exploration_goals(density), goals[:2])
    # MEGA and OMEGA: the rarest candidates, ties in the published order (rows 3, then 1 and 2 tied, not 0).
    candidates = GoalCandidates(goals, np.array([3.0, -1.0, -1.0, -5.0], np.float32), -10.0, 0.0)
    np.testing.assert_array_equal(published_exploration_goals(candidates, count=3), goals[[3, 1, 2]])
    np.testing.assert_array_equal(published_exploration_goals(candidates, count=10), goals[[3, 1, 2, 0]])
    matched = MatchedTasks(object_starts=goals + 100, desired_goals=goals + 200, goals=goals[1:])
    np.testing.assert_array_equal(published_exploration_goals(matched), goals[1:])
    assert published_exploration_goals(None).shape == (0, 3)


@pytest.mark.parametrize("strategy", [Strategy.HER, Strategy.CHER, Strategy.MEP, Strategy.DCRL])
def test_a_strategy_before_its_first_fit_publishes_no_exploration_goals(strategy):
    from dcrl.services.curriculum import make_goal_strategy

    state = make_goal_strategy(single_worker(env_id="FetchPush-v4", curriculum={"strategy": strategy})).state()
    view = recorder(strategy=strategy.value).close_epoch(state, 1, 50)
    assert view.exploration_goals.shape == (0, 3) and view.strategy == strategy.value


def test_the_view_takes_the_goals_published_at_the_evaluation():
    state = CurriculumState(1, 0.5, 0.0, DensityGoals(np.full((5, 3), 1.3, np.float32), np.zeros((0, 3), np.float32)))
    view = recorder().close_epoch(state, 1, 50)
    np.testing.assert_array_equal(view.exploration_goals, np.full((5, 3), 1.3, np.float32))
    assert view.table == TABLE and view.table_height == HEIGHT and view.obstacles.shape == (1, 4)


# --- files ---------------------------------------------------------------------------------------------------------


def some_view(epoch: int = 1, env_steps: int = 5000, seed: int = 0) -> GoalView:
    rng = np.random.default_rng(seed)
    return GoalView(
        epoch=epoch,
        env_steps=env_steps,
        strategy="dcrl",
        env_id="FetchPush-v4",
        achieved_goals=rng.uniform([1.1, 0.5, 0.42], [1.5, 1.0, 0.43], (40, 3)),
        below_table_goals=rng.uniform([1.5, 0.5, 0.0], [1.6, 1.0, 0.1], (3, 3)),
        desired_goals=rng.uniform([1.2, 0.6, 0.42], [1.5, 0.9, 0.43], (10, 3)),
        exploration_goals=rng.uniform([1.2, 0.6, 0.42], [1.5, 0.9, 0.43], (7, 3)),
        table=TABLE,
        table_height=HEIGHT,
        desired_region=(1.2, 1.5, 0.6, 0.9),
        obstacles=np.array([[1.23, 1.27, 0.41, 0.69]]),
        episodes=80,
    )


def test_a_view_file_round_trips_and_loads_without_pickle(tmp_path):
    view = some_view(epoch=3)
    path = save_goal_view(view, tmp_path)
    assert path == tmp_path / "goals" / "epoch_0003.npz" == goal_view_path(tmp_path, 3)
    with np.load(path, allow_pickle=False) as arrays:
        assert all(arrays[name].dtype != object for name in arrays.files)
    loaded = load_goal_view(path)
    for name in ("epoch", "env_steps", "strategy", "env_id", "table", "table_height", "desired_region", "episodes"):
        assert getattr(loaded, name) == getattr(view, name), name
    for name in ("achieved_goals", "below_table_goals", "desired_goals", "exploration_goals", "obstacles"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(view, name))


def test_views_load_by_epoch_and_a_resumed_run_drops_those_after_its_checkpoint(tmp_path):
    for epoch in (10, 2, 1):
        save_goal_view(some_view(epoch, env_steps=100 * epoch), tmp_path)
    (tmp_path / "goals" / "notes.txt").write_text("not a view")
    assert [v.epoch for v in load_goal_views(tmp_path)] == [1, 2, 10]
    assert load_goal_views(tmp_path / "elsewhere") == []
    removed = prune_goal_views(tmp_path, after_env_steps=200)
    assert [p.name for p in removed] == ["epoch_0010.npz"]
    assert [v.epoch for v in load_goal_views(tmp_path)] == [1, 2]


def test_a_view_of_a_bad_shape_is_refused():
    view = some_view()
    with pytest.raises(ValueError, match="achieved_goals must have shape"):
        GoalView(**{**view.__dict__, "achieved_goals": np.zeros(3)})
    with pytest.raises(ValueError, match="x0 > x1"):
        GoalView(**{**view.__dict__, "table": (2.0, 1.0, 0.0, 1.0)})
    with pytest.raises(ValueError, match="epoch >= 1"):
        GoalView(**{**view.__dict__, "epoch": 0})


# --- drawing -------------------------------------------------------------------------------------------------------


def test_the_figure_has_a_row_per_run_and_a_column_per_epoch(tmp_path):
    runs = {"Ours": tmp_path / "ours", "HER": tmp_path / "her"}
    for run_dir in runs.values():
        for epoch in (1, 2, 3):
            save_goal_view(some_view(epoch, env_steps=epoch * 5000, seed=epoch), run_dir)
    figure = draw_goal_figure(runs, [1, 3])
    axes = figure.get_axes()
    assert len(axes) == 4
    assert [ax.get_ylabel() for ax in axes] == ["Ours", "", "HER", ""]
    assert axes[1].get_title() == "epoch 3, 15,000 steps"
    # Each axis holds the table, the region and the wall (patches) and the four kinds of goals (scatters).
    assert len(axes[0].patches) == 3 and len(axes[0].collections) == 4
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    assert buffer.getvalue()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_missing_epoch_names_the_run_and_the_epochs_it_has(tmp_path):
    for epoch in (1, 2):
        save_goal_view(some_view(epoch), tmp_path / "ours")
    with pytest.raises(ValueError, match=r"run 'Ours' .* no goal view of epoch 5; the epochs it has: 1, 2"):
        draw_goal_figure({"Ours": tmp_path / "ours"}, [1, 5])
    with pytest.raises(ValueError, match="the epochs it has: none"):
        draw_goal_figure({"Empty": tmp_path / "empty"}, [1])
    with pytest.raises(ValueError, match="at least one run and one epoch"):
        draw_goal_figure({"Ours": tmp_path / "ours"}, [])


def test_a_view_renders_as_an_rgb_image():
    image = render_goal_view(some_view(), size_inches=3.0, dpi=50)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.shape[1] == 150 and image.min() < 128 < image.max()  # something drawn on white


# --- scene geometry ------------------------------------------------------------------------------------------------


def test_a_box_turned_a_quarter_about_z_swaps_its_x_and_y_extents():
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    low, high = box_extent(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.1, 0.2]), quarter)
    np.testing.assert_allclose(low, [0.9, 1.5, 2.8])
    np.testing.assert_allclose(high, [1.1, 2.5, 3.2])
    eighth = np.array([[math.sqrt(0.5), -math.sqrt(0.5), 0], [math.sqrt(0.5), math.sqrt(0.5), 0], [0, 0, 1]])
    low, high = box_extent(np.zeros(3), np.array([1.0, 1.0, 1.0]), eighth)
    np.testing.assert_allclose(high, [math.sqrt(2), math.sqrt(2), 1.0])  # the square's diagonal along x and y
    assert bounding_rectangle(np.array([[1.0, 5.0, 9.0], [3.0, 4.0, 0.0]])) == (1.0, 3.0, 4.0, 5.0)


def test_the_scenes_are_read_from_their_mujoco_models():
    push = scene_geometry("FetchPush-v4")
    # gymnasium-robotics' table: body at (1.3, 0.75, 0.2), box half-sizes (0.25, 0.35, 0.2).
    np.testing.assert_allclose(push.table, (1.05, 1.55, 0.4, 1.1))
    assert push.table_height == pytest.approx(0.4) and push.obstacles == ()
    # FetchPush's goals: the gripper's start + U(-0.15, 0.15) in x and y.
    env = make_env("FetchPush-v4")
    x, y = env.unwrapped.initial_gripper_xpos[:2]  # type: ignore[attr-defined]
    env.close()
    np.testing.assert_allclose(push.desired_region, (x - 0.15, x + 0.15, y - 0.15, y + 0.15), atol=0.002)
    obstacle = scene_geometry("dcrl/FetchPushObstacle-v0")
    # Two 4 cm walls at x = 1.25, 28 cm long, around the 12 cm gap from y = 0.69 to 0.81.
    np.testing.assert_allclose(sorted(obstacle.obstacles), [(1.23, 1.27, 0.41, 0.69), (1.23, 1.27, 0.81, 1.09)])
    x0, x1, y0, y1 = obstacle.desired_region
    assert x1 < 1.23 and (y0, y1) == pytest.approx((0.5, 1.0), abs=0.002)  # beyond the walls
    assert scene_geometry("FetchPush-v4") is push  # read once per process


# --- update windows ------------------------------------------------------------------------------------------------


def test_a_window_closes_once_it_holds_every_updates_with_their_weighted_means():
    windows = UpdateWindowTally(first_update=100, every=40)
    assert windows.add(1.0, -1.0, -2.0, 16) is None
    assert windows.add(1.0, -1.0, -2.0, 16) is None
    window = windows.add(4.0, 2.0, -8.0, 16)
    assert window is not None and (window.first_update, window.last_update) == (100, 148)
    assert window.critic_loss == pytest.approx((32 * 1.0 + 16 * 4.0) / 48)
    assert window.actor_loss == pytest.approx((32 * -1.0 + 16 * 2.0) / 48)
    assert window.mean_q == pytest.approx((32 * -2.0 + 16 * -8.0) / 48)
    assert window.updates_per_second > 0
    big = windows.add(0.5, 0.5, 0.5, 100)  # one bulk larger than the window: one log, not two
    assert big is not None and (big.first_update, big.last_update) == (148, 248)


def test_a_resumed_run_folder_purges_the_update_windows_after_its_checkpoint(tmp_path, monkeypatch):
    config = RunConfig(env_id="FetchReach-v4", run_dir=str(tmp_path))
    windows = [UpdateWindow(a, a + 40, 1.0, 0.5, -1.0, 10.0) for a in (0, 40, 80)]
    folder = RunFolder(tmp_path, config)
    for window in windows:
        folder.log_update_window(window)
    folder.close()
    # TensorBoard reads a folder's event files in the order of their names, which start with the second they were
    # opened: a resumed run is a later process, so its file sorts after the stopped run's. Within one test both
    # open in the same second and the names would sort by a per-process counter (".10" before ".9"), so the
    # resumed writer is made to open one minute later.
    import time as real_time
    import types

    from tensorboard.summary.writer import event_file_writer

    later = types.SimpleNamespace(time=lambda: real_time.time() + 60)
    monkeypatch.setattr(event_file_writer, "time", later)
    # The checkpoint was taken at 40 updates (and 2000 env steps): the window ending at 120 is the stopped run's.
    folder = RunFolder.resume(tmp_path, config, env_steps=2000)
    folder.log_update_window(UpdateWindow(40, 80, 2.0, 0.5, -1.0, 10.0))
    folder.close()
    scalars = events(tmp_path / "updates").Scalars("updates/critic_loss")
    assert [(event.step, event.value) for event in scalars] == [(40, 1.0), (80, 2.0)]


# --- a serial run --------------------------------------------------------------------------------------------------


def reach(path: Path, steps: int = 300, eval_every: int = 100) -> RunConfig:
    return reproducible_reach(
        path,
        seed=2,
        curriculum={"refit_every_episodes": 2},
        ddpg={"batch_size": 64, "hidden_size": 32},
        replay={"capacity": 5000},
        schedule={"total_env_steps": steps, "eval_every_env_steps": eval_every, "eval_episodes": 2},
    ).resolved()


def events(folder: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0})
    accumulator.Reload()
    return accumulator


def test_a_serial_run_writes_a_view_per_epoch_and_its_tensorboard_images_and_update_windows(tmp_path):
    config = reach(tmp_path / "run", steps=500)
    trainer = SerialTrainer(config, RunFolder(tmp_path / "run", config))
    try:
        trainer.run()
    finally:
        trainer.close()
        trainer.run_folder.close()  # type: ignore[union-attr]
    views = load_goal_views(tmp_path / "run")
    rows = read_metrics(tmp_path / "run")
    names = [f"epoch_000{epoch}.npz" for epoch in range(1, 6)]
    assert [p.name for p in sorted((tmp_path / "run" / "goals").iterdir())] == names
    assert [v.env_steps for v in views] == [int(r["env_steps"]) for r in rows] == [100, 200, 300, 400, 500]
    for view in views:
        # Two actors' 50-step episodes, 100 env steps an epoch: 2 episodes, 10 achieved goals each, in the air.
        assert view.episodes == 2 and len(view.achieved_goals) + len(view.below_table_goals) == 20
        assert view.env_id == "FetchReach-v4" and view.strategy == "dcrl" and view.table == pytest.approx(TABLE)
    # DCRL fits once both buffers hold 10 goals (10 episodes): then the view holds the goals it publishes.
    assert len(views[3].exploration_goals) == 0 and len(views[4].exploration_goals) > 0
    images = events(tmp_path / "run")
    assert GOAL_VIEW_TAG in images.Tags()["images"]
    assert [event.step for event in images.Images(GOAL_VIEW_TAG)] == [100, 200, 300, 400, 500]
    updates = events(tmp_path / "run" / "updates")
    assert {"updates/critic_loss", "updates/actor_loss", "updates/mean_q", "updates/updates_per_second"} <= set(
        updates.Tags()["scalars"]
    )
    steps = [event.step for event in updates.Scalars("updates/critic_loss")]
    every = config.schedule.broadcast_every_updates
    assert steps and steps == sorted(steps) and steps[-1] <= trainer.learner.updates
    assert all(b - a >= every for a, b in zip([0, *steps], steps, strict=False))  # at most one per window
    assert all(math.isfinite(e.value) for e in updates.Scalars("updates/mean_q"))


def test_a_trainer_without_a_run_folder_records_nothing_to_disk(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    trainer = SerialTrainer(reach(tmp_path / "unused", steps=100))
    try:
        trainer.run()
    finally:
        trainer.close()
    assert list(tmp_path.iterdir()) == [] and trainer.goal_recorder.epoch_ends == [100]


def test_a_resumed_serial_run_writes_the_views_of_an_uninterrupted_one(tmp_path):
    whole = reach(tmp_path / "whole", steps=600, eval_every=200)
    cut = reach(tmp_path / "cut", steps=600, eval_every=200)
    for config, stop_at in ((whole, None), (cut, 300)):  # a round is 100 env steps: stopped inside epoch 2
        trainer = SerialTrainer(config, RunFolder(config.run_dir, config, tensorboard=False))  # type: ignore[arg-type]
        try:
            trainer.run(stop_early=(lambda t=trainer, s=stop_at: s is not None and t.env_steps >= s))
        finally:
            trainer.close()
            trainer.run_folder.close()  # type: ignore[union-attr]
    assert [v.epoch for v in load_goal_views(tmp_path / "cut")] == [1]
    resumed = SerialTrainer(cut)
    try:
        resumed.resume(tmp_path / "cut" / "checkpoints" / "resume.pt")
        resumed.run_folder = RunFolder.resume(tmp_path / "cut", cut, resumed.env_steps, tensorboard=False)
        resumed.run()
    finally:
        resumed.close()
        resumed.run_folder.close()  # type: ignore[union-attr]
    a, b = load_goal_views(tmp_path / "whole"), load_goal_views(tmp_path / "cut")
    assert [v.epoch for v in a] == [v.epoch for v in b] == [1, 2, 3]
    for x, y in zip(a, b, strict=True):
        assert x.episodes == y.episodes == 4  # epoch 2 is whole: its episodes before the stop came from the checkpoint
        for name in ("achieved_goals", "below_table_goals", "desired_goals", "exploration_goals"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))


# --- the curriculum service ----------------------------------------------------------------------------------------


class FakeRuntime:
    """What CurriculumService needs of a ServiceRuntime outside `declare` and `step`: no Zenoh session."""

    def __init__(self) -> None:
        self.rejections = Rejections("curriculum/test")

    def latest_slot(self) -> LatestSlot:
        return LatestSlot()


def reach_episode(rng: np.random.Generator, z: float = 0.6) -> Episode:
    achieved = rng.uniform([1.1, 0.5, z], [1.5, 1.0, z + 0.1], (51, 3)).astype(np.float32)
    desired = rng.uniform([1.2, 0.6, 0.45], [1.5, 0.9, 0.8], 3).astype(np.float32)
    return Episode(
        observation=np.zeros((51, 10), np.float32),
        achieved_goal=achieved,
        action=np.zeros((50, 4), np.float32),
        goal=desired,
        desired_goal=desired.copy(),
        success=False,
        exploration=False,
        policy_version=1,
    )


def service(run_dir: Path | None, config: RunConfig) -> CurriculumService:
    checkpoint = run_dir / "curriculum-resume.pt" if run_dir is not None else None
    return CurriculumService(config, FakeRuntime(), checkpoint=checkpoint, run_dir=run_dir)  # type: ignore[arg-type]


def epochs_of_600_steps(config: RunConfig) -> RunConfig:
    """`config` with epochs of 12 FetchReach episodes: a test result closes one once 6 have arrived since the last."""
    return dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, eval_every_env_steps=600))


def test_the_curriculum_service_writes_a_view_on_each_test_result_and_resumes_its_open_epoch(tmp_path):
    config = epochs_of_600_steps(single_worker(env_id="FetchReach-v4", seed=1, curriculum={"refit_every_episodes": 2}))
    rng = np.random.default_rng(0)
    first = service(tmp_path, config)
    for _ in range(12):
        first.take_episode(reach_episode(rng))
    first.take_test_result(data.TestResult(env_steps=600, success_rate=0.5, episodes=2, policy_version=3))
    for _ in range(5):
        first.take_episode(reach_episode(rng))
    first.save_checkpoint()  # as the service does when it stops
    first.close_goal_writer()
    view = load_goal_view(tmp_path / "goals" / "epoch_0001.npz")
    assert (view.epoch, view.env_steps, view.episodes) == (1, 600, 12)
    assert len(view.exploration_goals) > 0  # DCRL has fitted: the exploration goals it publishes are in the view

    resumed = service(tmp_path, config)
    resumed.resume()
    for _ in range(3):
        resumed.take_episode(reach_episode(rng))
    resumed.take_test_result(data.TestResult(env_steps=1000, success_rate=0.5, episodes=2, policy_version=5))
    resumed.close_goal_writer()
    second = load_goal_view(tmp_path / "goals" / "epoch_0002.npz")
    assert (second.epoch, second.env_steps, second.episodes) == (2, 1000, 5 + 3)  # whole across the restart
    images = events(tmp_path / "curriculum")
    assert [event.step for event in images.Images(GOAL_VIEW_TAG)] == [600, 1000]
    assert not list(tmp_path.glob("events.out.tfevents.*"))  # the run folder's own events are the learner's

    # A learner resumed from its checkpoint at 600 evaluates 1000 again: epoch 2 again, its old image purged.
    for _ in range(6):
        resumed.take_episode(reach_episode(rng))
    resumed.take_test_result(data.TestResult(env_steps=1000, success_rate=0.5, episodes=2, policy_version=5))
    resumed.close_goal_writer()
    assert [v.epoch for v in load_goal_views(tmp_path)] == [1, 2] and load_goal_views(tmp_path)[1].episodes == 6
    assert [event.step for event in events(tmp_path / "curriculum").Images(GOAL_VIEW_TAG)] == [600, 1000]


def test_a_curriculum_service_without_a_run_folder_records_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # Nothing to record views for: no time spent on them either (the first would build an env to read the scene).
    monkeypatch.setattr("dcrl.core.goal_scatter.scene_geometry", lambda env_id: pytest.fail("read the scene"))
    curriculum = service(None, single_worker(env_id="FetchReach-v4"))
    curriculum.take_episode(reach_episode(np.random.default_rng(1)))
    curriculum.take_test_result(data.TestResult(env_steps=50, success_rate=0.0, episodes=1, policy_version=1))
    assert list(tmp_path.iterdir()) == [] and curriculum.goal_recorder is None


def test_a_real_curriculum_process_writes_a_view_when_a_test_result_arrives(processes: ProcessOwner, tmp_path):
    from dcrl.protocol import encode_episode, encode_test_result

    config = epochs_of_600_steps(single_worker(env_id="FetchReach-v4", seed=4, curriculum={"refit_every_episodes": 2}))
    services = Services(config, tmp_path, processes)
    (tmp_path / "config.json").write_text(json.dumps(config.to_dict()))
    services.spawn("curriculum", services.command("curriculum", "--run-dir", str(tmp_path / "run")))
    monitor = Monitor(services)
    try:
        monitor.wait_for("the curriculum's status", lambda: monitor.counter("curriculum", "episodes") is not None, 120)
        assert monitor.session is not None
        rng = np.random.default_rng(2)
        for sequence in range(1, 13):
            payload = encode_episode(dataclasses.replace(reach_episode(rng), sequence=sequence))
            monitor.session.put(services.keys.episodes(0), payload)
        monitor.wait_for("12 episodes", lambda: (monitor.counter("curriculum", "episodes") or 0) >= 12, 60, services)
        monitor.session.put(services.keys.test_results, encode_test_result(data.TestResult(600, 0.25, 2, 1)))
        path = tmp_path / "run" / "goals" / "epoch_0001.npz"
        wait_until("the goal view", path.is_file, 60, services.logs)
        view = load_goal_view(path)
        assert (view.epoch, view.env_steps, view.episodes, view.env_id) == (1, 600, 12, "FetchReach-v4")
    finally:
        monitor.close()
        codes = services.stop()
    assert codes == {"curriculum": 0}, services.logs()
    assert GOAL_VIEW_TAG in events(tmp_path / "run" / "curriculum").Tags()["images"]
