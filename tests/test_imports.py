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


def test_no_service_imports_another_and_the_shared_packages_import_no_service() -> None:
    """The layout's rule: the model (dcrl/agent), the wire contract (protocol/) and the shared types import no
    service; a service imports the shared packages, never another service. Read from the source, statically."""
    import ast
    from pathlib import Path

    root = Path(__file__).parents[1]
    services = ("actor", "learner", "curriculum")

    def imported(path: Path) -> set[str]:
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
        return names

    broken = []
    for service in services:
        others = [f"dcrl.services.{other}" for other in services if other != service]
        for path in (root / "services" / service).glob("*.py"):
            broken += [f"{path.relative_to(root)} imports {m}" for m in imported(path) if m.startswith(tuple(others))]
    for folder in ("dcrl/agent", "protocol"):
        for path in (root / folder).glob("*.py"):
            broken += [f"{path.relative_to(root)} imports {m}" for m in imported(path) if m.startswith("dcrl.services")]
    assert broken == []
