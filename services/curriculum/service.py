"""`dcrl curriculum`: the GoalStrategy behind Zenoh.

It feeds every valid episode and test result to the strategy, and publishes the strategy's state whenever it changes
(a refit, or a new epsilon after a test result), keeping the newest for late joiners' queries.

With a run folder it also draws the curriculum as it moves: a test result closes an epoch of its goals (the
episodes it received since the last one, and the exploration goals it now publishes) into a goal view,
`<run_dir>/goals/epoch_<NNNN>.npz` and an image in `<run_dir>/curriculum` (TensorBoard, `curriculum/goals`): the
learner writes the run folder's own events, and two writers must not share one events file. Closing an epoch also
writes the curriculum's checkpoint.

Anyone may put test results on an unsecured router, so what a test result costs is bounded by the curriculum's own
episodes, not by the results: every result moves epsilon at once (a cheap update), but an epoch closes only once half
an epoch of episodes (`eval_every_env_steps` / 2 env steps) has arrived since the previous close (`closes_an_epoch`);
a result that comes sooner waits, and a newer one replaces it (counted in `test_results_coalesced`); the one waiting
when the curriculum stops closes the last epoch. A learner's results are an epoch of episodes apart, so each of them
closes its epoch at once. The view is drawn on a thread of its own (`views.GoalViewWriter`), off the message path.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

from dcrl.core.agent.policy import Policy, weight_templates
from dcrl.core.checkpoint import load_checkpoint, save_atomically
from dcrl.core.config import RunConfig
from dcrl.core.data import (
    CurriculumPayload,
    CurriculumState,
    DensityGoals,
    Episode,
    GoalCandidates,
    MatchedTasks,
    TestResult,
)
from dcrl.core.goal_scatter import GoalRecorder, load_renderer
from dcrl.core.runs import CURRICULUM_CHECKPOINT
from dcrl.core.strategies import strategy_parts
from dcrl.protocol import CURRICULUM_QOS, decode_episode, decode_policy, decode_test_result, encode_curriculum
from dcrl.services.runtime import Inbox, KeyedInbox, ServiceRuntime

from .strategy import GoalStrategy, make_goal_strategy
from .views import GoalViewWriter

log = logging.getLogger("dcrl.curriculum")


def epoch_episodes(config: RunConfig) -> int:
    """The episodes of one epoch of the run: `eval_every_env_steps` of the task's whole episodes, rounded up."""
    return max(1, math.ceil(config.schedule.eval_every_env_steps / config.task.max_episode_steps))


def closes_an_epoch(episodes_since_close: int, episodes_per_epoch: int) -> bool:
    """Whether a test result may close the open epoch now: half an epoch of episodes has arrived since the last close.

    Half, not a whole one: the curriculum receives the episodes that the learner inserts before its test, and more
    while its limiter holds some back, but a few may still be on their way when the result arrives.
    """
    return episodes_since_close >= max(1, episodes_per_epoch // 2)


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
        self.views = GoalViewWriter(run_dir) if run_dir is not None else None
        self.episodes_per_epoch = epoch_episodes(config)
        self.episodes_since_close = 0
        self.waiting_result: TestResult | None = None  # the newest test result that has closed no epoch yet
        self.test_results_taken = 0
        self.test_results_coalesced = 0  # replaced by a newer one while waiting: they moved epsilon, closed nothing
        self.epochs_closed = 0

    def save_checkpoint(self) -> None:
        if self.checkpoint is not None:
            state = {
                "strategy": self.strategy.state_dict(),
                "episodes_seen": self.episodes_seen,
                "episodes_since_close": self.episodes_since_close,
            }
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
        self.episodes_since_close = int(state["episodes_since_close"])
        # A service without a run folder keeps no goal views, so its checkpoint holds none.
        if self.goal_recorder is not None and "goal_recorder" in state:
            self.goal_recorder.load_state_dict(state["goal_recorder"])
            ends = self.goal_recorder.epoch_ends
            # The images after the checkpoint's last view are the stopped service's: TensorBoard drops them.
            if self.views is not None and ends:
                self.views = GoalViewWriter(self.views.run_dir, purge_step=ends[-1] + 1)

    def declare(self) -> None:
        keys = self.runtime.keys
        self.publisher = self.runtime.declare_publisher(keys.curriculum, CURRICULUM_QOS)
        self.runtime.subscribe(keys.all_episodes, self.episodes.callback)
        self.runtime.subscribe(keys.test_results, self.test_results.callback)
        self.runtime.serve_latest(keys.latest_curriculum, lambda: self.payload)
        if strategy_parts(self.config.curriculum.strategy).needs_critic:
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
                # A result may close an epoch: the episodes that came meanwhile belong to the epoch it closes.
                self.take_waiting_episodes(0.0)
                self.take_test_result(result)
            message = self.test_results.get_nowait()
        self.close_epoch_if_due()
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
        self.episodes_since_close += 1

    def take_test_result(self, result: TestResult) -> None:
        """One valid test result: to the strategy (epsilon follows it); it closes the epoch once one is due."""
        self.strategy.observe_test_success(result.success_rate, result.episodes)
        log.info("test success %.2f at %d env steps", result.success_rate, result.env_steps)
        self.test_results_taken += 1
        if self.waiting_result is not None:
            self.test_results_coalesced += 1
        self.waiting_result = result
        self.close_epoch_if_due()

    def close_epoch_if_due(self, last: bool = False) -> None:
        """Close the open epoch with the waiting test result if `closes_an_epoch` allows (`last`: the service stops,
        so the result waiting closes the run's last epoch whatever its length)."""
        result = self.waiting_result
        if result is None or not (last or closes_an_epoch(self.episodes_since_close, self.episodes_per_epoch)):
            return
        self.waiting_result = None
        self.record_goal_view(result.env_steps)
        self.episodes_since_close = 0
        self.epochs_closed += 1
        self.save_checkpoint()  # once an epoch: a restarted curriculum loses at most one epoch of goals

    def record_goal_view(self, env_steps: int) -> None:
        """Close the open epoch at `env_steps` with the goals published now; with a run folder, hand its view to the
        writer's thread."""
        recorder = self.goal_recorder
        if recorder is None or self.views is None:
            return
        # A learner resumed from an earlier checkpoint evaluates an epoch again: its images from there on go.
        went_back = bool(recorder.epoch_ends) and env_steps <= recorder.epoch_ends[-1]
        view = recorder.close_epoch(self.strategy.state(), recorder.epoch_for(env_steps), env_steps)
        self.views.submit(view, purge_from=env_steps if went_back else None)

    def close_goal_writer(self) -> None:
        """Write the views handed over, then close TensorBoard's writer (a later view opens it again)."""
        if self.views is not None:
            self.views.close()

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
            # None published yet: no epsilon to report, rather than a made-up 0.
            **({"epsilon": state.epsilon} if state else {}),
            "test_success": state.test_success if state else 0.0,
            "goals_published": float(published_goals(state.payload) if state else 0),
            "overflowed": float(self.episodes.overflowed + self.test_results.overflowed),
            "test_results": float(self.test_results_taken),
            "test_results_coalesced": float(self.test_results_coalesced),
            "epochs_closed": float(self.epochs_closed),
            "goal_views": float(self.views.written if self.views is not None else 0),
            "goal_views_dropped": float(self.views.dropped if self.views is not None else 0),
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
        if service.views is not None:
            service.views.open()
        service.declare()
        while not runtime.should_stop():
            service.step(wait=0.05)
            runtime.publish_status(service.status())
        service.close_epoch_if_due(last=True)
        service.save_checkpoint()
        service.close_goal_writer()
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
