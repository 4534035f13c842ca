"""`dcrl curriculum`: the GoalStrategy behind Zenoh.

It feeds every valid episode and test result to the strategy, and publishes the strategy's state whenever it changes
(a refit, or a new epsilon after a test result), keeping the newest for late joiners' queries.

With a run folder it also draws the curriculum as it moves: every test result closes an epoch of its goals (the
episodes it received since the last one, and the exploration goals it now publishes) into a goal view,
`<run_dir>/goals/epoch_<NNNN>.npz` and an image in `<run_dir>/curriculum` (TensorBoard, `curriculum/goals`): the
learner writes the run folder's own events, and two writers must not share one events file.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from dcrl.agent.policy import Policy, weight_templates
from dcrl.checkpoint import load_checkpoint, save_atomically
from dcrl.config import RunConfig
from dcrl.data import (
    CurriculumPayload,
    CurriculumState,
    DensityGoals,
    Episode,
    GoalCandidates,
    MatchedTasks,
    TestResult,
)
from dcrl.goal_scatter import GoalRecorder, load_renderer, write_goal_view
from dcrl.protocol import CURRICULUM_QOS, decode_episode, decode_policy, decode_test_result, encode_curriculum
from dcrl.runs import CURRICULUM_CHECKPOINT
from dcrl.services.runtime import Inbox, KeyedInbox, ServiceRuntime

from .strategy import GoalStrategy, make_goal_strategy

log = logging.getLogger("dcrl.curriculum")


class CurriculumService:
    def __init__(
        self,
        config: RunConfig,
        runtime: ServiceRuntime,
        strategy: GoalStrategy | None = None,
        checkpoint: Path | None = None,
        run_dir: Path | None = None,
    ) -> None:
        self.config = config
        self.runtime = runtime
        self.task = config.task
        self.strategy = strategy or make_goal_strategy(config)
        # Episodes are small and cheap to take in; the actors' credit window bounds how many can be in flight.
        # One queue per actor key, read in turn: a flood on one key cannot crowd out the real actors' episodes.
        self.episodes = KeyedInbox("curriculum episodes", capacity_per_key=256, max_keys=1024)
        self.test_results = Inbox("curriculum test results", capacity=256)
        self.policies = runtime.latest_slot()
        self.templates = weight_templates(self.task, config.ddpg, with_critic=True)
        self.episodes_seen = 0
        self.published: CurriculumState | None = None
        self.payload: bytes | None = None
        self.checkpoint = checkpoint
        # Goal views go to the run folder; without one there is nothing to record them for, and no time is spent
        # on them (the first view reads the scene: an env built, seconds in which the curriculum would not publish).
        self.run_dir = run_dir
        curriculum = config.curriculum
        self.goal_recorder = (
            GoalRecorder(self.task.env_id, curriculum.strategy.value, exploration_goals=curriculum.exploration_goals)
            if run_dir is not None
            else None
        )
        self._goal_writer: Any = None  # SummaryWriter of <run_dir>/curriculum, opened by the first view
        self._goal_writer_purge: int | None = None

    def save_checkpoint(self) -> None:
        if self.checkpoint is not None:
            state = {"strategy": self.strategy.state_dict(), "episodes_seen": self.episodes_seen}
            if self.goal_recorder is not None:
                state["goal_recorder"] = self.goal_recorder.state_dict()
            save_atomically(state, self.checkpoint)

    def resume(self) -> None:
        """Continue from the checkpoint: the goal buffers, selections, p_s window and generator of the strategy."""
        if self.checkpoint is None:
            raise ValueError("--resume needs the run folder (--run-dir) that holds the curriculum's checkpoint")
        state = load_checkpoint(self.checkpoint)
        self.strategy.load_state_dict(state["strategy"])
        self.episodes_seen = int(state["episodes_seen"])
        # Checkpoints written before goal views, or by a service without a run folder, have none.
        if self.goal_recorder is not None and "goal_recorder" in state:
            self.goal_recorder.load_state_dict(state["goal_recorder"])
            ends = self.goal_recorder.epoch_ends
            # The images after the checkpoint's last view are the stopped service's: TensorBoard drops them.
            self._goal_writer_purge = ends[-1] + 1 if ends else None

    def declare(self) -> None:
        keys = self.runtime.keys
        self.publisher = self.runtime.declare_publisher(keys.curriculum, CURRICULUM_QOS)
        self.runtime.subscribe(keys.all_episodes, self.episodes.callback)
        self.runtime.subscribe(keys.test_results, self.test_results.callback)
        self.runtime.serve_latest(keys.latest_curriculum, lambda: self.payload)
        if self.config.curriculum.strategy.values_goals:
            # HGG values its pool's trajectories with the learner's critic: the latest policy is all it needs.
            self.runtime.subscribe(keys.policy, self.policies.callback)
        self.publish_if_changed()

    def step(self, wait: float) -> None:
        """Take in what arrived (waiting up to `wait` s for an episode), then publish a changed state."""
        self.take_waiting_episodes(wait)
        message = self.policies.take()
        if message is not None:
            snapshot = self.runtime.rejections.decode(
                lambda payload: decode_policy(payload, self.task, *self.templates), message
            )
            if snapshot is not None:
                self.strategy.observe_policy(Policy.from_snapshot(snapshot, self.task, self.config.ddpg))
        message = self.test_results.get_nowait()
        while message is not None:
            result = self.runtime.rejections.decode(decode_test_result, message)
            if result is not None:
                # A result closes an epoch's goal view: the episodes that came while the last one was drawn (or
                # the checkpoint written) belong to the epoch this one closes.
                self.take_waiting_episodes(0.0)
                self.take_test_result(result)
            message = self.test_results.get_nowait()
        self.publish_if_changed()

    def take_waiting_episodes(self, wait: float) -> None:
        """Every episode waiting in the inbox (waiting up to `wait` s for the first)."""
        message = self.episodes.get(timeout=wait) if wait > 0 else self.episodes.get_nowait()
        while message is not None:
            episode = self.runtime.rejections.decode(lambda payload: decode_episode(payload, self.task), message)
            if episode is not None:
                self.take_episode(episode)
            message = self.episodes.get_nowait()

    def take_episode(self, episode: Episode) -> None:
        """One valid training episode, to the strategy and the open epoch's goals."""
        self.strategy.observe_episode(episode)
        if self.goal_recorder is not None:
            self.goal_recorder.observe_episode(episode)
        self.episodes_seen += 1

    def take_test_result(self, result: TestResult) -> None:
        """One valid test result: to the strategy (epsilon follows it), then it closes the epoch's goal view."""
        self.strategy.observe_test_success(result.success_rate, result.episodes)
        log.info("test success %.2f at %d env steps", result.success_rate, result.env_steps)
        self.record_goal_view(result.env_steps)
        self.save_checkpoint()  # once an epoch: a restarted curriculum loses at most one epoch of goals

    def record_goal_view(self, env_steps: int) -> None:
        """Close the open epoch at `env_steps` with the goals published now; with a run folder, write it there."""
        recorder = self.goal_recorder
        if recorder is None or self.run_dir is None:
            return
        # A learner resumed from an earlier checkpoint evaluates an epoch again: its images from there on go.
        went_back = bool(recorder.epoch_ends) and env_steps <= recorder.epoch_ends[-1]
        view = recorder.close_epoch(self.strategy.state(), recorder.epoch_for(env_steps), env_steps)
        if went_back:
            self.close_goal_writer()
            self._goal_writer_purge = env_steps
        try:
            write_goal_view(view, self.run_dir, self.goal_writer())
        except OSError as error:  # a view is for watching: a full disk must not stop the curriculum
            log.error("could not write the goal view of epoch %d: %s", view.epoch, error)

    def goal_writer(self) -> Any:
        """The SummaryWriter of `<run_dir>/curriculum` (opened once, purging a stopped service's later images)."""
        if self._goal_writer is None and self.run_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._goal_writer = SummaryWriter(
                log_dir=str(self.run_dir / "curriculum"), purge_step=self._goal_writer_purge
            )
            self._goal_writer_purge = None
        return self._goal_writer

    def close_goal_writer(self) -> None:
        if self._goal_writer is not None:
            self._goal_writer.close()
            self._goal_writer = None

    def publish_if_changed(self) -> None:
        state = self.strategy.state()
        old = self.published
        if old is not None and (old.version, old.epsilon) == (state.version, state.epsilon):
            return
        self.published = state
        self.payload = encode_curriculum(state)
        self.publisher.put(self.payload)

    def status(self) -> dict[str, float]:
        state = self.published
        return {
            "episodes": float(self.episodes_seen),
            "curriculum_version": float(state.version if state else 0),
            "epsilon": state.epsilon if state else 0.0,
            "test_success": state.test_success if state else 0.0,
            "goals_published": float(published_goals(state.payload) if state else 0),
            "overflowed": float(self.episodes.overflowed + self.test_results.overflowed),
        }


def run_curriculum(
    config: RunConfig, runtime: ServiceRuntime, run_dir: Path | None = None, resume: bool = False
) -> None:
    """Serve the curriculum until stopped; with a run folder it checkpoints there, and `resume` continues from it."""
    checkpoint = run_dir / "checkpoints" / CURRICULUM_CHECKPOINT if run_dir is not None else None
    if checkpoint is not None:
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
    service = CurriculumService(config, runtime, checkpoint=checkpoint, run_dir=run_dir)
    try:
        if resume:
            service.resume()
            log.info("resumed after %d episodes", service.episodes_seen)
        if service.goal_recorder is not None:
            # What the first goal view needs, now rather than at the first test result, while episodes arrive: the
            # scene's geometry (one env built), matplotlib and TensorBoard's writer (seconds each to import).
            service.goal_recorder.prepare()
            load_renderer()
            service.goal_writer()
        service.declare()
        while not runtime.should_stop():
            service.step(wait=0.05)
            runtime.publish_status(service.status())
        service.save_checkpoint()
        runtime.publish_status(service.status(), force=True)
    finally:
        service.close_goal_writer()


def published_goals(payload: CurriculumPayload) -> int:
    """How many goals a payload offers the actors (the status counter `goals_published`)."""
    match payload:
        case DensityGoals():
            return len(payload.exploration_goals)
        case GoalCandidates() | MatchedTasks():
            return len(payload.goals)
        case _:
            return 0
