"""What importing a part of dcrl loads: the wire contract and the configs need a task's spec, not its simulator."""

from __future__ import annotations

import sys

from .harness import ProcessOwner

SIMULATOR_MODULES = ("mujoco", "gymnasium", "gymnasium_robotics")


def test_the_protocol_and_the_config_load_no_simulator(processes: ProcessOwner) -> None:
    # A fresh interpreter: this one has long since imported the envs for other tests.
    script = (
        "import sys\n"
        "import dcrl.config\n"
        "import dcrl.protocol\n"
        "from dcrl.envs import TASKS, TaskSpec, task_spec\n"
        "assert isinstance(task_spec('dcrl/FetchThrowBall-v0'), TaskSpec) and 'FetchPush-v4' in TASKS\n"
        f"print(' '.join(name for name in {SIMULATOR_MODULES!r} if name in sys.modules))\n"
    )
    result = processes.run([sys.executable, "-c", script], timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"importing the protocol and the config loaded {result.stdout.strip()}"
