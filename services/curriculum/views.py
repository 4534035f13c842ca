"""The curriculum's goal views written off its message path: a thread of their own, one view waiting at most.

Drawing a view (matplotlib, `dcrl.core.goal_scatter.render_goal_view`) takes about a second on a busy machine; done
where the messages are taken in, a burst of test results stops the curriculum for as many seconds (its status goes
stale, episodes pile up). Here the service hands a closed view over and goes on; the thread saves it into the run folder
and adds its image to `<run_dir>/curriculum` (TensorBoard). A view handed over while another still waits replaces
it, and is counted in `dropped`: the service closes at most one epoch per half an epoch of episodes, so this happens
only when drawing falls that far behind.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from dcrl.core.goal_scatter import GoalView, write_goal_view

log = logging.getLogger("dcrl.curriculum")


class GoalViewWriter:
    """Writes goal views into `run_dir` on its own thread, started by the first view and ended by `close`.

    `purge_step`: TensorBoard drops the images from that step on when the writer opens (a resumed service's first
    writer drops those the stopped one wrote after its checkpoint). The SummaryWriter is opened by `open` (the
    service does it at start-up: TensorBoard's import takes seconds), else by the first view, and used only by the
    thread from then on.
    """

    def __init__(self, run_dir: Path, purge_step: int | None = None) -> None:
        self.run_dir = run_dir
        self.written = 0
        self.dropped = 0
        self._purge_step = purge_step
        self._writer: Any = None  # torch.utils.tensorboard.SummaryWriter
        self._ready = threading.Condition()
        self._waiting: tuple[GoalView, int | None] | None = None
        self._busy = False
        self._closing = False
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        """Open TensorBoard's writer now, on this thread, before any view is handed over."""
        with self._ready:
            if self._thread is None:
                self._open_writer()

    def submit(self, view: GoalView, purge_from: int | None = None) -> None:
        """Hand `view` over; `purge_from`: the run went back to that step, so its later images go first."""
        with self._ready:
            if self._waiting is not None:
                self.dropped += 1
                log.warning("goal view of epoch %d dropped: the one after it came before it was drawn",
                            self._waiting[0].epoch)  # fmt: skip
                # The newer view's purge covers the dropped one's: both ask to drop images from a step on.
                older = self._waiting[1]
                purge_from = older if purge_from is None else purge_from if older is None else min(older, purge_from)
            self._waiting = (view, purge_from)
            if self._thread is None:
                self._closing = False
                self._thread = threading.Thread(target=self._run, name="goal-views", daemon=True)
                self._thread.start()
            self._ready.notify_all()

    def flush(self) -> None:
        """Wait until every view handed over is written."""
        with self._ready:
            self._ready.wait_for(lambda: self._waiting is None and not self._busy)

    def close(self) -> None:
        """Write what waits, end the thread and close TensorBoard's writer; a later `submit` starts them again."""
        with self._ready:
            self._closing = True
            self._ready.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join()
        with self._ready:
            self._thread = None
            if self._writer is not None:
                self._writer.close()
                self._writer = None

    def _open_writer(self) -> Any:
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.run_dir / "curriculum"), purge_step=self._purge_step)
            self._purge_step = None
        return self._writer

    def _run(self) -> None:
        while True:
            with self._ready:
                self._ready.wait_for(lambda: self._waiting is not None or self._closing)
                if self._waiting is None:
                    return
                (view, purge_from), self._waiting = self._waiting, None
                self._busy = True
            try:
                if purge_from is not None and self._writer is not None:
                    self._writer.close()
                    self._writer = None
                if purge_from is not None:
                    self._purge_step = purge_from
                write_goal_view(view, self.run_dir, self._open_writer())
                self.written += 1
            except OSError as error:  # a view is for watching: a full disk must not stop the curriculum
                log.error("could not write the goal view of epoch %d: %s", view.epoch, error)
            finally:
                with self._ready:
                    self._busy = False
                    self._ready.notify_all()
