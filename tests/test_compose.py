"""compose.yaml cannot run here (no docker engine): parse it and check every command against the real CLI."""

from importlib.metadata import version
from pathlib import Path

import pytest
import typer
import yaml

from dcrl.cli import app

COMPOSE = Path(__file__).resolve().parent.parent / "compose.yaml"


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


def test_router_image_is_pinned_to_the_installed_zenoh(compose):
    assert compose["services"]["zenohd"]["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"


def test_every_dcrl_service_connects_to_the_router(compose):
    services = compose["services"]
    assert set(services) == {"zenohd", "curriculum", "learner", "actor"}
    router_port = services["zenohd"]["command"][services["zenohd"]["command"].index("--listen") + 1].rsplit(":", 1)[1]
    for name in ("curriculum", "learner", "actor"):
        command = services[name]["command"]
        assert command[command.index("--connect") + 1] == f"tcp/zenohd:{router_port}"
        assert command[command.index("--mode") + 1] == "client"
        assert "zenohd" in services[name]["depends_on"]


def test_every_command_is_a_valid_dcrl_invocation(compose):
    group = typer.main.get_command(app)
    for name in ("curriculum", "learner", "actor"):
        arguments = compose["services"][name]["command"]
        with group.make_context("dcrl", list(arguments), resilient_parsing=False) as context:
            command_name, command, rest = group.resolve_command(context, list(arguments))
            assert command_name == name
            # Parsing checks every option's name, type and range without running the service.
            command.make_context(command_name, rest, parent=context)


def test_a_bad_command_would_be_caught():
    group = typer.main.get_command(app)
    with pytest.raises(typer.TyperException):
        arguments = ["actor", "--n", "0"]
        with group.make_context("dcrl", list(arguments)) as context:
            command_name, command, rest = group.resolve_command(context, arguments)
            command.make_context(command_name, rest, parent=context)


def test_services_agree_on_task_seed_and_run(compose):
    def flag(command, name):
        return command[command.index(name) + 1]

    commands = [compose["services"][name]["command"] for name in ("curriculum", "learner", "actor")]
    for name in ("--env", "--seed", "--run"):
        assert len({flag(command, name) for command in commands}) == 1
