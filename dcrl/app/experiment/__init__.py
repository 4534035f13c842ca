"""`dcrl experiment`: a grid of runs from one TOML file, run as a resumable queue, followed, and drawn as figures.

A grid names tasks, strategies and seeds, the settings every run shares, and optional *variants* (extra runs with
settings on top, for ablations and parameter studies). Each (task, strategy, variant, seed) is one run folder
`<out>/<task with / -> _>-<strategy>[-<variant>]-s<seed>`, trained by its own `python -m dcrl train` subprocess.
docs/experiments.md has the format and what each command prints.

Three rules make the queue safe to stop, restart and run twice:

- **The folder is the truth.** A run is *finished* when its metrics.csv says so (its last epoch reached the budget
  the grid gives it, or the run's stop_at_test_success); a run with a resume checkpoint is *continued* with
  `--resume`; one with neither starts (with `--overwrite` only when the folder holds a partial run without a
  checkpoint). `experiment-state.json` only adds what a folder cannot say (attempts, exit codes, job ids, logs), so
  losing it loses no progress and never makes a finished run run again.
- **One process per run.** A run is started only under an exclusive `flock` on `<out>/locks/<run>.lock`, and the
  `dcrl train` process inherits the locked descriptor: the lock is held exactly as long as the run's process lives
  (even if the queue that started it is killed) and the kernel drops it when that process dies, so a lock is never
  stale. `status` tells running from stopped by trying the lock; a second queue skips a locked run. Every `dcrl
  train` also holds its own folder's run.lock (`dcrl.core.runs.holding_run_folder`), so a run started outside the grid
  shows as running and is skipped too.
- **Stopping is not failing.** SIGINT or SIGTERM to the queue sends SIGTERM to every run it started (each writes a
  checkpoint after its current round and stops), waits for them and exits 130 with the command that continues. A run
  that exits after a signal is *interrupted*; any other non-zero exit is *failed*, recorded, and retried the next time
  the queue runs.

Everything is validated before anything starts: every run's `RunConfig` is built from the grid (so a typo in a
task, a strategy or a setting fails at once, with dcrl.core.config's own message prefixed by the grid key), and a run
folder that already holds a run with other settings than the grid gives it is refused.

The executors: `local` (the queue in `queue`, N runs at a time), `submitit-local` (the same runs as submitit jobs on
this machine, N at a time, through the job function the Slurm path uses) and `slurm` (one Slurm array through
submitit, parameters from the grid's [slurm] table; a job that reaches its time limit checkpoints its run and is
requeued, and the requeued job resumes it).

The modules, each importing only those above it:

- `grid`: a grid as validated (`Grid`, `GridRun`, `FigureSpec`, `figure_runs`).
- `grid_values`: the checks of a grid file's values, each naming the key and what is allowed.
- `grid_file`: the grid file, read and validated whole (`load_grid`).
- `folders`: what a run folder says (`read_progress`, `is_finished`), what the queue does with it (`decide`,
  `train_command`) and how an attempt ended (`outcome_of`); the enums `Action`, `Outcome`, `Executor`.
- `state`: the run locks (`RunLock`, `run_holder`, `lock_path`) and the state file (`StateFile`, `StateRecord`).
- `attempt`: one attempt at a run, shared by every executor (`Ticket`, `begin_attempt`, `Attempt`, `RunJob`, the
  submitit job function).
- `status`: each run's state (`run_state`, `status_of`) and the table of `dcrl experiment status` (`print_status`).
- `queue`: the queue on this machine (`plan`, `run_queue`, `print_summary`) and the Slurm array (`submit_slurm`).
- `figures`: the grid's [[figures]]: curves, the wall-time table, the goals (`DRAWERS`).
- `cli`: the commands `dcrl experiment run`, `status` and `figures` (`experiment_app`).

Only what other packages use is exported here: `experiment_app` (mounted by dcrl/app/cli/__init__.py) and `load_grid`.
"""

from dcrl.app.experiment.cli import experiment_app
from dcrl.app.experiment.grid_file import load_grid

__all__ = ["experiment_app", "load_grid"]
