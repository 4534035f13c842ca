"""Whether a run starts or resumes in its folder, from which checkpoint, and what a resume may change: the one
decision behind every way of starting a run (`dcrl train`, serial or distributed, `dcrl learner`, `dcrl curriculum`,
`dcrl.train`).

A caller says who trains in the folder (`Mode`) and what the user asked (`Intent`, and whether a new run may replace
the run the folder holds) and gets a `ResumePlan` back, or the `ConfigError` the user is shown: a resume without its
checkpoint, a new run in a folder that holds one. `plan_run` only reads the folder. The plan a caller acts on is
asked while it holds the folder (`dcrl.core.runs.holding_run_folder`), so that nothing changes the folder between
the plan and the run; then the caller clears the replaced run (`ResumePlan.clear_replaced_run`), reads
`ResumePlan.checkpoint` and opens the run folder. What must be known sooner (the mode `dcrl train --resume` goes on
in, whether a service builds its config from the run's own, `resumes`) is asked before as well, of the same rules.

A resume continues the run its config.json describes, so that a serial run resumed computes what one never stopped
would have: it may change only `RESUME_MAY_CHANGE` (`refuse_resume_flags`, `resumed_config`,
`checked_resume_config`).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dcrl.core import runs
from dcrl.core.config import RunConfig
from dcrl.core.errors import ConfigError
from dcrl.core.presets import merge_settings
from dcrl.core.settings import declared_settings


class Mode(enum.StrEnum):
    """Who trains in the folder, and so which resume checkpoint a resume continues from."""

    SERIAL = "serial"  # dcrl train --serial: every role in one process
    DISTRIBUTED = "distributed"  # dcrl train: the launcher's services; the run goes on where its learner stopped
    LEARNER = "learner"  # dcrl learner
    CURRICULUM = "curriculum"  # dcrl curriculum, in the folder of its learner's run

    def checkpoint(self, folder: Path) -> Path:
        """The resume checkpoint of this mode in the run folder `folder`."""
        return folder / "checkpoints" / _CHECKPOINT_NAMES[self]


_CHECKPOINT_NAMES = {
    Mode.SERIAL: runs.SERIAL_CHECKPOINT,
    Mode.DISTRIBUTED: runs.LEARNER_CHECKPOINT,
    Mode.LEARNER: runs.LEARNER_CHECKPOINT,
    Mode.CURRICULUM: runs.CURRICULUM_CHECKPOINT,
}


class Intent(enum.StrEnum):
    """What the user asked of the folder."""

    NEW = "new"  # a new run
    RESUME = "resume"  # --resume: continue the run from the mode's checkpoint
    CONTINUE = "continue"  # --continue: resume where the folder holds the mode's checkpoint, else start

    @classmethod
    def asked(cls, resume: bool, continue_run: bool = False) -> Intent:
        """What the flags ask: --resume, else --continue, else a new run."""
        if resume:
            return cls.RESUME
        return cls.CONTINUE if continue_run else cls.NEW


@dataclass(frozen=True)
class ResumePlan:
    """How a run starts in its folder, as `plan_run` decided it."""

    folder: Path
    mode: Mode
    resumes: bool
    """Continue the run from `checkpoint`; else start a new one."""
    overwrites: bool
    """A new run that first clears the run the folder holds, if any (--overwrite); never set on a resume."""

    @property
    def checkpoint(self) -> Path:
        """The mode's resume checkpoint: what a resume reads, and what the run writes as it trains."""
        return self.mode.checkpoint(self.folder)

    def clear_replaced_run(self) -> None:
        """With `overwrites`, remove what the replaced run wrote into the folder; nothing otherwise."""
        if self.overwrites:
            runs.check_new_run_folder(self.folder, overwrite=True)


def trained_mode(folder: Path) -> Mode:
    """How the run in `folder` was trained, which is how a resume that is not told continues it: serially when the
    folder holds the serial checkpoint alone (`dcrl.core.runs.trained_serially`), else distributed."""
    return Mode.SERIAL if runs.trained_serially(folder) else Mode.DISTRIBUTED


def resumes(folder: Path, mode: Mode, intent: Intent) -> bool:
    """Whether `intent` continues the run in `folder`: --resume always, --continue when the folder holds the mode's
    checkpoint. A service asks it before it builds its config (a resumed one's is the run's own)."""
    return intent is Intent.RESUME or (intent is Intent.CONTINUE and mode.checkpoint(folder).is_file())


def plan_run(folder: Path, mode: Mode, intent: Intent, overwrite: bool = False) -> ResumePlan:
    """The plan of `intent` for `mode` in `folder`, or the ConfigError that refuses it; reads the folder, writes
    nothing.

    A resume is refused without its mode's checkpoint; a whole run's (serial or distributed) first when the folder
    holds neither mode's, since then the way out is the same whichever mode was asked: start again. A new run is
    refused in a folder that holds a run (`dcrl.core.runs.RunFolderExistsError`) unless `overwrite` lets it replace
    that run. The curriculum shares its learner's folder, so the run there is the learner's: a curriculum that starts
    anew in it (one restarted before its first checkpoint) is never refused, and never clears it.
    """
    if mode is Mode.CURRICULUM and overwrite:
        raise ValueError("overwrite: the curriculum's folder holds its learner's run, which only the learner replaces")
    if intent is Intent.RESUME and mode in (Mode.SERIAL, Mode.DISTRIBUTED):
        _refuse_a_folder_without_checkpoints(folder)
    resuming = resumes(folder, mode, intent)
    plan = ResumePlan(folder, mode, resumes=resuming, overwrites=overwrite and not resuming)
    if resuming and not plan.checkpoint.is_file():
        raise ConfigError(_missing_checkpoint(plan))
    if not resuming and not overwrite and mode is not Mode.CURRICULUM:
        runs.check_new_run_folder(folder, overwrite=False)  # without overwrite it only refuses: reads, writes nothing
    return plan


def _refuse_a_folder_without_checkpoints(folder: Path) -> None:
    if not any(mode.checkpoint(folder).is_file() for mode in (Mode.SERIAL, Mode.DISTRIBUTED)):
        raise ConfigError(
            f"--resume: {folder}/checkpoints holds no checkpoint to continue from ({runs.SERIAL_CHECKPOINT} of a "
            f"serial run, {runs.LEARNER_CHECKPOINT} of a distributed one; a run that ended before its first has "
            "none): start it again with --overwrite"
        )


def _missing_checkpoint(plan: ResumePlan) -> str:
    """Why `plan`'s resume cannot be; a whole run's was most likely trained the other way."""
    whose = {Mode.SERIAL: "serial", Mode.CURRICULUM: "curriculum"}.get(plan.mode, "learner")
    message = f"--resume: {plan.folder} has no {whose} checkpoint ({plan.checkpoint})"
    if plan.mode is Mode.SERIAL:
        return message + "; was it started without --serial?"
    if plan.mode is Mode.DISTRIBUTED:
        return message + "; was it started with --serial?"
    return message


RESUME_MAY_CHANGE = ("schedule.total_env_steps", "device", "ddpg.precision")
"""What a resumed run may change in its own config.json: a further step budget, the learner's device (checkpoints
hold host tensors, so a run started on a GPU continues on a CPU) and its precision (checkpoints hold fp32 weights and
optimizer state whatever the precision was). `dcrl train --resume` takes the flags of these settings only; a
resumed service takes none (its launcher wrote them into the config.json it reads)."""

RESUME_MAY_DIFFER = (*RESUME_MAY_CHANGE, "run_dir")
"""The settings in which the config given to a resume may differ from the run's config.json
(`dcrl.core.runs.config_differences`): what it may change, and run_dir, where the folder is now (a folder moved or named
by another path holds the same run). Everything else is the run's own. `dcrl experiment` lets its folders differ in
torch_threads too (`dcrl.app.experiment.folders.GRID_MAY_DIFFER`): it asks whether a folder holds the grid's run, not
which config continues it, and its resumes keep the folder's threads."""


def refuse_resume_flags(setting_flags: Mapping[str, str], other_flags: Sequence[str] = ()) -> None:
    """Refuse a `dcrl train --resume` given more than `RESUME_MAY_CHANGE`: `setting_flags` are the flags of the
    settings given, by setting name; `other_flags` the options given that a resume takes none of (--config,
    --overwrite)."""
    refused = [flag for name, flag in setting_flags.items() if name not in RESUME_MAY_CHANGE] + list(other_flags)
    if refused:
        flags = {entry.name: entry.flag for entry in declared_settings(RunConfig)}
        *first, last = (flags[name] for name in RESUME_MAY_CHANGE)
        raise ConfigError(
            f"--resume continues a run with its own config.json; it takes only {', '.join(first)} and {last}, "
            f"not {refused}"
        )


def resumed_config(folder: Path, overrides: dict[str, Any]) -> RunConfig:
    """The config of the run in `folder`, with `overrides` (config.json's layout, `RESUME_MAY_CHANGE`) on top."""
    data = merge_settings(runs.load_run_config(folder).to_dict(), overrides)
    data["run_dir"] = str(folder)
    return RunConfig.from_dict(data).resolved()


def checked_resume_config(config: RunConfig, folder: Path) -> RunConfig:
    """`config`, resolved, if it is the config.json of the run in `folder` but for `RESUME_MAY_DIFFER`; else a
    ConfigError naming each setting that differs, with both values."""
    saved = runs.load_run_config(folder)
    resolved = config.resolved()
    differences = runs.config_differences(saved, resolved, RESUME_MAY_DIFFER)
    if differences:
        raise ConfigError(
            f"resume continues the run in {folder} with its own config.json (dcrl.core.runs.load_run_config); it may "
            f"change only {', '.join(RESUME_MAY_CHANGE)}, not: "
            + "; ".join(difference.as_resume_note() for difference in differences)
        )
    return dataclasses.replace(resolved, run_dir=folder)
