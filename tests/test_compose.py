"""compose.yaml needs a docker engine (scripts/compose-check.sh runs it for real): here it is parsed, every command
checked against the real CLI, and the secured setup against the files `dcrl secure init` writes. The same for
compose.local.yaml, the override that runs `dcrl router` where the eclipse/zenoh image cannot be pulled."""

import json
import re
import shlex
from importlib.metadata import version
from pathlib import Path

import pytest
import typer
import yaml
from typer.testing import CliRunner

from dcrl.app.cli import app
from dcrl.app.security.access import ROUTER
from dcrl.app.security.folder import Files

COMPOSE = Path(__file__).resolve().parent.parent / "compose.yaml"
LOCAL = COMPOSE.parent / "compose.local.yaml"
VARIABLE = re.compile(r"\$\{(\w+):-([^}]*)\}")
"""compose's `${NAME:-default}`: the only form of variable compose.yaml uses."""
ROLES = {"curriculum": "curriculum", "learner": "learner", "actor": "actor"}
"""compose service -> its role in the secured run."""
MOUNT = "/run/secrets"  # where compose mounts a service's secrets


def interpolate(text: str, environment: dict[str, str] | None = None) -> str:
    """What compose makes of `text` with `environment` (none set: every default)."""
    environment = environment or {}
    assert "$" not in VARIABLE.sub("", text), "only ${NAME:-default} variables"
    return VARIABLE.sub(lambda match: environment.get(match[1], match[2]), text)


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(interpolate(COMPOSE.read_text()))


@pytest.fixture(scope="module")
def local():
    return yaml.safe_load(LOCAL.read_text())


def flag(command, name):
    return command[command.index(name) + 1]


def mounted(service) -> dict[str, str]:
    """target file name -> source secret name, of a compose service."""
    return {entry["target"]: entry["source"] for entry in service.get("secrets", [])}


@pytest.fixture(scope="module")
def secrets(tmp_path_factory):
    """The folder the `dcrl secure init` line in compose.yaml's comment writes (into a temporary folder)."""
    lines = [
        line.lstrip("# ").strip() for line in COMPOSE.read_text().splitlines() if line.startswith("#   dcrl secure")
    ]
    assert len(lines) == 1, lines
    arguments = shlex.split(lines[0])
    assert arguments[:3] == ["dcrl", "secure", "init"] and arguments[3] == "secrets"
    folder = tmp_path_factory.mktemp("compose") / "secrets"
    result = CliRunner().invoke(app, ["secure", "init", str(folder), *arguments[4:]])
    assert result.exit_code == 0, result.output
    return folder


def test_router_image_is_pinned_to_the_installed_zenoh(compose):
    assert compose["services"]["zenohd"]["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"


def test_every_dcrl_service_uses_its_own_secured_config(compose):
    services = compose["services"]
    assert set(services) == {"zenohd", *ROLES}
    for name, role in ROLES.items():
        command = services[name]["command"]
        assert flag(command, "--zenoh-config") == f"{MOUNT}/{role}.json5"
        # The config sets client mode and the router's TLS endpoint: no flag may override them with plain TCP.
        assert "--connect" not in command and "--mode" not in command and "--listen" not in command
        assert "zenohd" in services[name]["depends_on"]


def test_the_router_runs_the_secured_config_with_rest_off(compose):
    command = compose["services"]["zenohd"]["command"]
    assert flag(command, "-c") == f"{MOUNT}/{ROUTER}.json5"
    assert flag(command, "--rest-http-port") == "none"
    assert "--listen" not in command  # the config's TLS listener only


def test_each_container_gets_only_its_own_secrets(compose):
    files = Files(Path("."))
    definitions = compose["secrets"]
    for name, role in [("zenohd", ROUTER), *ROLES.items()]:
        targets = mounted(compose["services"][name])
        assert set(targets) == {path.name for path in files.needed_by(role)}, name
        for target, source in targets.items():
            assert definitions[source]["file"] == f"./secrets/{target}"
    every = {entry["file"] for entry in definitions.values()}
    assert "./secrets/ca.key" not in every  # the CA's key never goes into a container


def test_the_documented_init_writes_what_compose_mounts(compose, secrets):
    for definition in compose["secrets"].values():
        assert (secrets / Path(definition["file"]).name).is_file(), definition
    router = json.loads((secrets / "router.json5").read_text())
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert compose["services"]["zenohd"]["ports"] == ["7447:7447"]
    run = {flag(compose["services"][name]["command"], "--run") for name in ROLES}
    assert len(run) == 1
    assert router["access_control"]["subjects"][0]["cert_common_names"][0].startswith(f"dcrl/{run.pop()}/")
    for name, role in [("zenohd", ROUTER), *ROLES.items()]:
        config = json.loads((secrets / f"{role}.json5").read_text())
        if role != ROUTER:
            assert config["connect"]["endpoints"] == ["tls/zenohd:7447"]
        tls = config["transport"]["link"]["tls"]
        paths = [value for key, value in tls.items() if key.endswith(("_certificate", "_private_key"))]
        paths += [config["transport"]["auth"]["usrpwd"].get("dictionary_file")] if role == ROUTER else []
        targets = mounted(compose["services"][name])
        for path in paths:  # every file a config names is mounted into that service's container
            assert Path(path).parent == Path(MOUNT) and Path(path).name in targets, (name, path)


def parses(name, arguments):
    """`dcrl ARGUMENTS` parses as the command `name`: every option's name, type and range, without running it."""
    group = typer.main.get_command(app)
    with group.make_context("dcrl", list(arguments), resilient_parsing=False) as context:
        command_name, command, rest = group.resolve_command(context, list(arguments))
        assert command_name == name
        command.make_context(command_name, rest, parent=context)


def test_every_command_is_a_valid_dcrl_invocation(compose):
    for name in ROLES:
        parses(name, compose["services"][name]["command"])


def test_the_task_and_schedule_default_to_fetchpush_and_the_paper_and_can_be_chosen():
    """DCRL_ENV and DCRL_PRESET choose them for every service at once; unset, compose.yaml runs what it always ran."""
    text = COMPOSE.read_text()
    assert dict(VARIABLE.findall(text)) == {"DCRL_ENV": "FetchPush-v4", "DCRL_PRESET": "paper"}
    chosen = yaml.safe_load(interpolate(text, {"DCRL_ENV": "FetchReach-v4", "DCRL_PRESET": "single-worker"}))
    for name in ROLES:
        command = chosen["services"][name]["command"]
        assert (flag(command, "--env"), flag(command, "--preset")) == ("FetchReach-v4", "single-worker")
        parses(name, command)


def test_a_bad_command_would_be_caught():
    group = typer.main.get_command(app)
    with pytest.raises(typer.TyperException):
        arguments = ["actor", "--n", "0"]
        with group.make_context("dcrl", list(arguments)) as context:
            command_name, command, rest = group.resolve_command(context, arguments)
            command.make_context(command_name, rest, parent=context)


def test_services_agree_on_task_seed_and_run(compose):
    commands = [compose["services"][name]["command"] for name in ROLES]
    for name in ("--env", "--preset", "--seed", "--run"):
        assert len({flag(command, name) for command in commands}) == 1


def test_the_run_folder_is_a_named_volume_the_image_user_can_write(compose):
    """A host path would be created by docker as root in a fresh clone, unwritable by the image's user."""
    learner = compose["services"]["learner"]
    volume, target = learner["volumes"][0].split(":")
    assert volume in compose["volumes"] and not volume.startswith((".", "/"))
    assert flag(learner["command"], "--run-dir").startswith(target + "/")
    dockerfile = (COMPOSE.parent / "Dockerfile").read_text()
    assert f"chown dcrl:dcrl {target}" in dockerfile and "USER dcrl" in dockerfile


def test_the_image_is_pinned_and_its_build_context_is_small():
    dockerfile = (COMPOSE.parent / "Dockerfile").read_text()
    arguments = dict(line.removeprefix("ARG ").split("=", 1) for line in dockerfile.splitlines()
                     if line.startswith("ARG ") and "=" in line)  # fmt: skip
    base = arguments["BASE_IMAGE"]  # the default; scripts/compose-check.sh gives a local one where it must
    assert base.count(".") >= 2 and "-" in base, base  # python:3.11.11-slim-bookworm, not a floating tag
    assert "FROM ${BASE_IMAGE}" in dockerfile.splitlines()
    # The CPU torch its comment promises, by default; the wheels stage is empty unless a build gives one.
    assert arguments["TORCH_INDEX_URL"] == "https://download.pytorch.org/whl/cpu"
    assert arguments["WHEELS_IMAGE"] == "scratch"
    ignored = (COMPOSE.parent / ".dockerignore").read_text().split()
    assert {".venv", "runs", ".git", "secrets"} <= set(ignored)


def test_a_restarted_learner_or_curriculum_container_continues_the_run(compose):
    for name in ("learner", "curriculum"):
        service = compose["services"][name]
        assert "--continue" in service["command"] and service["restart"] == "on-failure", name
        assert flag(service["command"], "--run-dir") == "/runs/compose"


def test_the_local_override_runs_dcrl_router_with_the_same_secured_config(compose, local):
    """compose.local.yaml replaces only the router's image and command: the same secrets, port and config file."""
    assert set(local["services"]) == {"zenohd"}
    router = local["services"]["zenohd"]
    assert set(router) <= {"build", "image", "command", "restart"}  # secrets, ports: compose.yaml's, merged
    assert router["image"] == compose["services"]["learner"]["image"]  # the dcrl image, built from this repository
    command = router["command"]
    assert command[0] == "router" and flag(command, "--zenoh-config") == f"{MOUNT}/{ROUTER}.json5"
    assert "--listen" not in command and "--connect" not in command  # the config's TLS listener only
    parses("router", command)
    # Where compose.yaml's zenohd command reads its config, the override reads the same file.
    assert flag(compose["services"]["zenohd"]["command"], "-c") == flag(command, "--zenoh-config")


def test_the_check_script_uses_the_documented_init_and_both_compose_files():
    script = (COMPOSE.parent / "scripts" / "compose-check.sh").read_text()
    assert "sed -n 's/^#   dcrl secure init //p' compose.yaml" in script  # the header's line, not a copy of it
    assert "compose.local.yaml" in script and "down -v" in script and "trap cleanup EXIT" in script
