"""dcrl: density-based curriculum for multi-goal reinforcement learning with sparse rewards.

The Python API, each name imported on first use (`import dcrl` loads neither torch nor the simulator):

- `RunConfig`: every setting of a run (dcrl/core/config.py), by default the paper's, as `dcrl train` runs it;
  `RunConfig.from_preset(name, settings)` builds one from a preset (`preset_names()`, `preset_settings(name,
  env_id)`) with a partial config.json layout on top.
- `Strategy`, `Ranking`: the values of `curriculum.strategy` and `curriculum.ranking`.
- `train(config, serial=True, resume=False, overwrite=False) -> TrainResult`: what `dcrl train` does (dcrl/app/api.py).
- `load_policy(run_dir) -> (RunConfig, Policy)`: a run's deterministic policy; `dcrl.app.play.play` plays it.
- `load_run_config(run_dir)`, `read_metrics(run_dir)`, `EpochMetrics`: a run folder's config and epochs.
- `ConfigError` (a ValueError): a setting or a run folder refused, with what is allowed; `RunFolderExistsError`, one
  of them; `TrainingError`: a distributed run whose service stopped for good.
"""

import importlib
import os
from typing import TYPE_CHECKING, Any

# OpenMP threads that wait by sleeping, not spinning. Set here, before anything imports torch, because OpenMP reads
# it once, when torch loads it. With the default spin-waiting, a learner on 2 threads ran 4x slower than on 1 (and
# 50x at batch 384) whenever anything else wanted the cores: each of the ~100 parallel regions of an update waits
# for a thread the scheduler has given away (docs/results.md, learner throughput). setdefault: a user's own
# OMP_WAIT_POLICY wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

if TYPE_CHECKING:
    from dcrl.app.api import TrainingError as TrainingError
    from dcrl.app.api import TrainResult as TrainResult
    from dcrl.app.api import train as train
    from dcrl.app.play import load_policy as load_policy
    from dcrl.core.config import Ranking as Ranking
    from dcrl.core.config import RunConfig as RunConfig
    from dcrl.core.config import Strategy as Strategy
    from dcrl.core.errors import ConfigError as ConfigError
    from dcrl.core.metrics import EpochMetrics as EpochMetrics
    from dcrl.core.presets import preset_names as preset_names
    from dcrl.core.presets import preset_settings as preset_settings
    from dcrl.core.runs import RunFolderExistsError as RunFolderExistsError
    from dcrl.core.runs import load_run_config as load_run_config
    from dcrl.core.runs import read_metrics as read_metrics

_LAZY = {
    "train": "dcrl.app.api",
    "TrainResult": "dcrl.app.api",
    "TrainingError": "dcrl.app.api",
    "RunConfig": "dcrl.core.config",
    "Strategy": "dcrl.core.config",
    "Ranking": "dcrl.core.config",
    "ConfigError": "dcrl.core.errors",
    "load_policy": "dcrl.app.play",  # torch and the simulator
    "preset_names": "dcrl.core.presets",
    "preset_settings": "dcrl.core.presets",
    "EpochMetrics": "dcrl.core.metrics",
    "RunFolderExistsError": "dcrl.core.runs",
    "load_run_config": "dcrl.core.runs",
    "read_metrics": "dcrl.core.runs",
}
"""Each exported name and the module that defines it, imported when the name is first used."""

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    """The exported names of `_LAZY`, each imported from its module on first use: `import dcrl` must stay light
    (the config and the wire contract load without torch or the simulator, and the services' processes start
    faster)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'dcrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later uses skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
