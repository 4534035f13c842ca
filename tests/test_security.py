"""The secured deployment: `dcrl secure init`'s files, and a router that enforces them, on loopback.

The network tests run a secured router in this process and open Zenoh clients with the configs `dcrl secure init`
wrote (or altered copies of them, as an attacker would). Whether a message got through is decided without sleeping:
the receiver's subscription is known to be in place (a legitimate probe reached it), the sender follows its message
with a `get`, which returns only after the router has handled everything the sender sent before it, and then a
legitimate publisher sends a marker; the receiver has the sender's message, if the router let it through, before the
marker (same priority, one queue). The same check reports a delivery where the sender may publish.
"""

from __future__ import annotations

import json
import stat
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from typer.testing import CliRunner

from dcrl.app.cli import app
from dcrl.app.launch import free_loopback_port
from dcrl.app.security.access import ROUTER, Role, access_control, common_name
from dcrl.app.security.certificates import issue, load_ca, make_ca
from dcrl.core.errors import ConfigError
from dcrl.core.runs import read_metrics
from dcrl.protocol import Keys, Status, decode_status, encode_status
from dcrl.protocol.session import SessionConfig, SessionError, open_session

from .harness import ProcessOwner, accepts, quick_config, wait_until

RUN = "sec"
KEYS = Keys(RUN)
ROLES = [role.value for role in Role]


def secure_init(directory: Path, *arguments: str) -> Any:
    """`dcrl secure init DIR ARGUMENTS...` in this process; the CliRunner result."""
    return CliRunner().invoke(app, ["secure", "init", str(directory), *arguments])


def initialized(directory: Path, port: int, *arguments: str) -> Path:
    result = secure_init(
        directory, "--run", RUN, "--router", f"tls/127.0.0.1:{port}", "--listen", f"tls/127.0.0.1:{port}", *arguments
    )
    assert result.exit_code == 0, result.output
    return directory


def config_of(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


# --- the files ------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    return initialized(tmp_path_factory.mktemp("secrets") / "s", free_loopback_port())


def test_private_keys_passwords_and_role_configs_are_readable_by_their_owner_only(secrets):
    def mode(name: str) -> int:
        return stat.S_IMODE((secrets / name).stat().st_mode)

    assert stat.S_IMODE(secrets.stat().st_mode) == 0o700
    for name in [
        "ca.key",
        "passwords.txt",
        f"{ROUTER}.key",
        *(f"{r}.key" for r in ROLES),
        *(f"{r}.json5" for r in ROLES),
    ]:
        assert mode(name) == 0o600, name
    for name in ["ca.pem", f"{ROUTER}.pem", f"{ROUTER}.json5", *(f"{r}.pem" for r in ROLES)]:
        assert mode(name) == 0o644, name


def test_an_existing_private_key_is_made_private_again(tmp_path):
    port = free_loopback_port()
    initialized(tmp_path, port)
    (tmp_path / "actor.key").chmod(0o644)
    initialized(tmp_path, port, "--overwrite")
    assert stat.S_IMODE((tmp_path / "actor.key").stat().st_mode) == 0o600


def test_every_certificate_is_signed_by_the_ca_and_names_its_role(secrets):
    ca = x509.load_pem_x509_certificate((secrets / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in [ROUTER, *ROLES]:
        certificate = x509.load_pem_x509_certificate((secrets / f"{name}.pem").read_bytes())
        certificate.verify_directly_issued_by(ca)  # raises if another key signed it
        assert certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f"dcrl/{RUN}/{name}"
        assert not certificate.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        usages = certificate.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert (ExtendedKeyUsageOID.SERVER_AUTH in usages) == (name == ROUTER)
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usages
    router = x509.load_pem_x509_certificate((secrets / "router.pem").read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(address) for address in names.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]


def test_the_router_certificate_names_every_router_endpoint(tmp_path):
    result = secure_init(tmp_path, "--run", RUN, "--router", "tls/zenohd:7447", "--router", "tls/[::1]:7447")
    assert result.exit_code == 0, result.output
    router = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == ["zenohd"]
    assert [str(address) for address in names.get_values_for_type(x509.IPAddress)] == ["::1"]
    assert config_of(tmp_path / "router.json5")["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert config_of(tmp_path / "actor.json5")["connect"]["endpoints"] == ["tls/zenohd:7447", "tls/[::1]:7447"]


def test_configs_are_tls_only_with_mutual_authentication_and_a_password_each(secrets):
    router = config_of(secrets / "router.json5")
    assert router["mode"] == "router"
    assert router["transport"]["link"]["protocols"] == ["tls"]
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    dictionary = dict(line.split(":", 1) for line in (secrets / "passwords.txt").read_text().splitlines())
    assert sorted(dictionary) == sorted(ROLES)
    assert len(set(dictionary.values())) == len(ROLES)
    for role in ROLES:
        client = config_of(secrets / f"{role}.json5")
        assert client["mode"] == "client"
        assert client["transport"]["link"]["protocols"] == ["tls"]
        tls = client["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        assert tls["connect_certificate"] == str((secrets / f"{role}.pem").resolve())
        assert client["transport"]["auth"]["usrpwd"] == {"user": role, "password": dictionary[role]}
    for name in [ROUTER, *ROLES]:
        zenoh.Config.from_file(str(secrets / f"{name}.json5"))  # zenoh itself accepts every file


def test_files_at_points_the_configs_at_a_mount(tmp_path):
    result = secure_init(tmp_path, "--run", RUN, "--router", "tls/zenohd:7447", "--files-at", "/run/secrets")
    assert result.exit_code == 0, result.output
    tls = config_of(tmp_path / "learner.json5")["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == "/run/secrets/ca.pem"
    assert tls["connect_private_key"] == "/run/secrets/learner.key"
    assert config_of(tmp_path / "router.json5")["transport"]["auth"]["usrpwd"]["dictionary_file"] == (
        "/run/secrets/passwords.txt"
    )
    assert "/run/secrets/learner.json5" in result.output


def test_an_existing_ca_signs_everything_and_its_key_stays_where_it_was(tmp_path):
    ca = make_ca(RUN)
    (tmp_path / "my-ca.pem").write_bytes(ca.certificate_pem())
    (tmp_path / "my-ca.key").write_bytes(ca.key_pem())
    out = tmp_path / "out"
    result = secure_init(
        out, "--run", RUN, "--router", "tls/h:7447", "--ca-cert", str(tmp_path / "my-ca.pem"),
        "--ca-key", str(tmp_path / "my-ca.key"),
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert not (out / "ca.key").exists()
    assert (out / "ca.pem").read_bytes() == ca.certificate_pem()
    x509.load_pem_x509_certificate((out / "learner.pem").read_bytes()).verify_directly_issued_by(ca.certificate)


def test_bad_inputs_are_refused_with_what_to_do(tmp_path):
    def refused(*arguments: str) -> str:
        result = secure_init(tmp_path / "x", *arguments)
        assert result.exit_code == 2, result.output
        assert not (tmp_path / "x").exists()  # nothing written
        return result.output

    assert "TLS only" in refused("--router", "tcp/h:7447")
    assert "--ca-cert and --ca-key go together" in refused("--router", "tls/h:7447", "--ca-cert", "ca.pem")
    assert "does not exist" in refused("--router", "tls/h:7447", "--ca-cert", "/no/ca.pem", "--ca-key", "/no/ca.key")
    assert "at most 48 characters" in refused("--router", "tls/h:7447", "--run", "r" * 50)
    assert "Missing option '--router'" in refused()
    existing = initialized(tmp_path / "again", free_loopback_port())
    result = secure_init(existing, "--router", "tls/h:7447")
    assert result.exit_code == 2 and "--overwrite" in result.output


def test_a_ca_that_is_not_one_or_does_not_match_its_key_is_refused(tmp_path):
    ca, other = make_ca(RUN), make_ca(RUN)
    leaf = issue(ca, "leaf")
    for name, credential in {"ca": ca, "other": other, "leaf": leaf}.items():
        (tmp_path / f"{name}.pem").write_bytes(credential.certificate_pem())
        (tmp_path / f"{name}.key").write_bytes(credential.key_pem())
    with pytest.raises(ConfigError, match="does not belong to the certificate"):
        load_ca(tmp_path / "ca.pem", tmp_path / "other.key")
    with pytest.raises(ConfigError, match="not a CA certificate"):
        load_ca(tmp_path / "leaf.pem", tmp_path / "leaf.key")
    (tmp_path / "garbage.pem").write_text("not a certificate")
    with pytest.raises(ConfigError, match="not a PEM certificate"):
        load_ca(tmp_path / "garbage.pem", tmp_path / "ca.key")
    assert load_ca(tmp_path / "ca.pem", tmp_path / "ca.key").certificate == ca.certificate


# --- the access-control rules, read as zenoh reads them -------------------------------------------------------------


def permitted(acl: dict[str, Any], role: str, flow: str, message: str, key: str) -> bool:
    """zenoh's decision with default deny: allowed if a rule of the role's policy for this flow and message has a
    key expression that includes `key`."""
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    policy_rules = [rid for policy in acl["policies"] if role in policy["subjects"] for rid in policy["rules"]]
    return any(
        flow in rules[rid]["flows"]
        and message in rules[rid]["messages"]
        and rules[rid]["permission"] == "allow"
        and any(zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) for expr in rules[rid]["key_exprs"])
        for rid in policy_rules
    )


ACL = access_control(KEYS)
PUBLISHERS = {
    KEYS.policy: {"learner"},
    KEYS.credits: {"learner"},
    KEYS.test_results: {"learner"},
    KEYS.stop: {"learner", "operator"},
    KEYS.curriculum: {"curriculum"},
    KEYS.episodes(7): {"actor"},
    KEYS.status("learner", "learner-1"): {"learner"},
    KEYS.status("actor", "7"): {"actor"},
    KEYS.status("curriculum", "0"): {"curriculum"},
    KEYS.status("launcher", "0"): {"operator"},
    KEYS.metrics("learner", "learner-1"): {"learner"},
    KEYS.latest_policy: set(),  # replies only, never puts
    KEYS.presence("learner", "1"): set(),
    "dcrl/other-run/policy": set(),
    "@/router/config": set(),
}


@pytest.mark.parametrize("key", list(PUBLISHERS))
def test_only_the_intended_roles_may_put_on_each_key(key):
    assert {role for role in ROLES if permitted(ACL, role, "ingress", "put", key)} == PUBLISHERS[key]


def test_status_and_metrics_are_readable_by_the_operator_and_the_monitor_only():
    for key in (KEYS.all_status, KEYS.all_metrics, KEYS.status("actor", "3"), KEYS.metrics("learner", "l")):
        readers = {role for role in ROLES if permitted(ACL, role, "ingress", "declare_subscriber", key)}
        assert readers == {"operator", "monitor"}, key
        assert {role for role in ROLES if permitted(ACL, role, "egress", "put", key)} == {"operator", "monitor"}


def test_the_monitor_may_read_status_and_metrics_and_nothing_else():
    allowed = [
        (flow, message, key)
        for flow in ("ingress", "egress")
        for message in (
            "put",
            "delete",
            "declare_subscriber",
            "query",
            "reply",
            "declare_queryable",
            "liveliness_token",
            "declare_liveliness_subscriber",
            "liveliness_query",
        )  # fmt: skip
        for key in [*PUBLISHERS, KEYS.all_status, KEYS.all_metrics, KEYS.all_presence, KEYS.latest_query, KEYS.stop]
        if permitted(ACL, "monitor", flow, message, key)
    ]
    assert {(flow, message) for flow, message, _ in allowed} == {("ingress", "declare_subscriber"), ("egress", "put")}
    assert all(key.startswith((f"{KEYS.root}/status/", f"{KEYS.root}/metrics/")) for *_, key in allowed)


def test_who_receives_weights_episodes_and_the_curriculum():
    def receivers(key: str) -> set[str]:
        subscribe = {role for role in ROLES if permitted(ACL, role, "ingress", "declare_subscriber", key)}
        assert subscribe == {role for role in ROLES if permitted(ACL, role, "egress", "put", key)}
        return subscribe

    assert receivers(KEYS.policy) == {"actor"}
    assert receivers(KEYS.credits) == {"actor"}
    assert receivers(KEYS.curriculum) == {"actor", "learner"}
    assert receivers(KEYS.all_episodes) == {"learner", "curriculum"}
    assert receivers(KEYS.test_results) == {"curriculum"}
    assert receivers(KEYS.stop) == {"learner", "curriculum", "actor", "operator"}


def test_queryables_queries_and_presence():
    def roles(flow: str, message: str, key: str) -> set[str]:
        return {role for role in ROLES if permitted(ACL, role, flow, message, key)}

    assert roles("ingress", "declare_queryable", KEYS.latest_policy) == {"learner"}
    assert roles("ingress", "reply", KEYS.latest_policy) == {"learner"}
    assert roles("ingress", "declare_queryable", KEYS.latest_curriculum) == {"curriculum"}
    assert roles("ingress", "query", KEYS.latest_query) == {"actor"}
    assert roles("ingress", "query", KEYS.latest_curriculum) == {"actor", "learner"}
    assert roles("egress", "query", KEYS.latest_query) == {"learner", "curriculum"}  # the actors' get reaches both
    assert roles("egress", "reply", KEYS.latest_policy) == {"actor"}
    for service, role in (("learner", "learner"), ("actor", "actor"), ("curriculum", "curriculum"),
                          ("launcher", "operator")):  # fmt: skip
        assert roles("ingress", "liveliness_token", KEYS.presence(service, "1")) == {role}
    assert roles("ingress", "declare_liveliness_subscriber", KEYS.all_presence) == {"operator"}
    # Actors and the learner watch the curriculum's presence: they drop its goals while it is gone.
    curriculum_presence = f"{KEYS.root}/presence/curriculum/*"
    assert roles("ingress", "declare_liveliness_subscriber", curriculum_presence) == {"operator", "actor", "learner"}
    assert roles("egress", "liveliness_token", KEYS.presence("curriculum", "0")) >= {"actor", "learner"}
    # Actors watch the learner's incarnation tokens: they follow the policies of the learner that is there.
    assert roles("ingress", "liveliness_token", KEYS.learner_incarnation(1_800_000_000_000)) == {"learner"}
    assert roles("ingress", "declare_liveliness_subscriber", KEYS.learner_presence) == {"operator", "actor"}
    assert roles("egress", "liveliness_token", KEYS.learner_incarnation(1_800_000_000_000)) == {"operator", "actor"}
    assert roles("ingress", "query", "@/**") == set()


def test_each_subject_needs_both_the_certificate_and_the_user_name():
    subjects = {subject["id"]: subject for subject in ACL["subjects"]}
    assert sorted(subjects) == sorted(ROLES)
    for role in ROLES:
        assert subjects[role]["cert_common_names"] == [f"dcrl/{RUN}/{role}"]
        assert subjects[role]["usernames"] == [role]
        assert set(subjects[role]) == {"id", "cert_common_names", "usernames"}  # both properties: AND


# --- a secured router, in this process ------------------------------------------------------------------------------


class Network:
    """A secured router in this process and clients of it; close() closes every session opened."""

    def __init__(self, folder: Path) -> None:
        self.port = free_loopback_port()
        self.secrets = initialized(folder / "secrets", self.port)
        self.folder = folder
        self.sessions: list[zenoh.Session] = []
        self.router = self.track(open_session(SessionConfig(mode="router", config_file=self.secrets / "router.json5")))

    def track(self, session: zenoh.Session) -> zenoh.Session:
        self.sessions.append(session)
        return session

    def config(self, role: str) -> dict[str, Any]:
        return config_of(self.secrets / f"{role}.json5")

    def client(self, role: str, config: dict[str, Any] | None = None) -> zenoh.Session:
        """A client with `role`'s config, or with `config` (an altered copy, as an attacker would write)."""
        path = self.secrets / f"{role}.json5"
        if config is not None:
            path = self.folder / f"altered-{len(self.sessions)}.json5"
            path.write_text(json.dumps(config))
        return self.track(open_session(SessionConfig(config_file=path)))

    def release(self, *sessions: zenoh.Session) -> None:
        for session in sessions:
            self.sessions.remove(session)
            session.close()

    def close(self) -> None:
        self.release(*reversed(self.sessions))


@pytest.fixture(scope="module")
def network(tmp_path_factory) -> Iterator[Network]:
    network = Network(tmp_path_factory.mktemp("network"))
    try:
        yield network
    finally:
        network.close()


def delivered(
    network: Network, sender: str, key: str, receiver: str, legit: str, sender_config: dict[str, Any] | None = None
) -> bool:
    """Whether a put on `key` by a client of role `sender` reaches a subscriber of role `receiver`.

    `legit`: a role that may publish on `key`, for the probe and the marker. `sender_config`: the sender's client
    uses this config instead of its role's."""
    received: list[bytes] = []
    lock = threading.Lock()

    def keep(sample: zenoh.Sample) -> None:
        with lock:
            received.append(sample.payload.to_bytes())

    def has(payload: bytes) -> bool:
        with lock:
            return payload in received

    receiving = network.client(receiver)
    publishing = network.client(legit)
    sending = network.client(sender, sender_config)
    try:
        receiving.declare_subscriber(key, keep)

        def probed() -> bool:
            publishing.put(key, b"probe")
            return has(b"probe")

        wait_until("the receiver's subscription", probed, 30)
        sending.put(key, b"forged")  # a plain put: the client sends it whoever listens, as an attacker's would
        started = time.monotonic()
        list(sending.get(f"{KEYS.root}/barrier", timeout=20.0))
        assert time.monotonic() - started < 15, "the router did not answer the sender's barrier query"
        publishing.put(key, b"marker")
        wait_until("the marker", lambda: has(b"marker"), 30)
    finally:
        network.release(receiving, publishing, sending)
    return has(b"forged")


FORGERIES = [
    ("actor", KEYS.policy, "actor", "learner"),
    ("actor", KEYS.credits, "actor", "learner"),
    ("actor", KEYS.test_results, "curriculum", "learner"),
    ("actor", KEYS.curriculum, "learner", "curriculum"),
    ("actor", KEYS.stop, "learner", "operator"),
    ("curriculum", KEYS.policy, "actor", "learner"),
    ("learner", KEYS.curriculum, "actor", "curriculum"),
    ("learner", KEYS.episodes(0), "curriculum", "actor"),
    ("operator", KEYS.policy, "actor", "learner"),
    ("monitor", KEYS.stop, "learner", "operator"),
    ("monitor", KEYS.episodes(0), "learner", "actor"),
]


@pytest.mark.process
@pytest.mark.parametrize(("sender", "key", "receiver", "legit"), FORGERIES)
def test_a_role_cannot_publish_what_is_not_its_own(network, sender, key, receiver, legit):
    assert not delivered(network, sender, key, receiver, legit)


ALLOWED = [
    ("learner", KEYS.policy, "actor"),
    ("actor", KEYS.episodes(0), "learner"),
    ("actor", KEYS.episodes(0), "curriculum"),
    ("curriculum", KEYS.curriculum, "actor"),
    ("learner", KEYS.test_results, "curriculum"),
    ("learner", KEYS.stop, "actor"),
    ("operator", KEYS.stop, "learner"),
]


@pytest.mark.process
@pytest.mark.parametrize(("sender", "key", "receiver"), ALLOWED)
def test_each_role_publishes_its_own_keys(network, sender, key, receiver):
    assert delivered(network, sender, key, receiver, legit=sender)


@pytest.mark.process
def test_the_actor_certificate_with_the_learner_password_is_nobody(network):
    mixed = network.config("actor")
    mixed["transport"]["auth"] = network.config("learner")["transport"]["auth"]
    assert not delivered(network, "actor", KEYS.episodes(0), "learner", "actor", sender_config=mixed)
    assert not delivered(network, "actor", KEYS.policy, "actor", "learner", sender_config=mixed)
    swapped = network.config("learner")
    swapped["transport"]["auth"] = network.config("actor")["transport"]["auth"]
    assert not delivered(network, "learner", KEYS.policy, "actor", "learner", sender_config=swapped)


@pytest.mark.process
def test_a_monitor_reads_status(network):
    monitor = network.client("monitor")
    statuses: list[Status] = []
    monitor.declare_subscriber(
        KEYS.all_status, lambda sample: statuses.append(decode_status(sample.payload.to_bytes()))
    )
    learner = network.client("learner")
    status = encode_status(Status("learner", "learner-1", time.time(), {"env_steps": 5.0}))

    def published() -> list[Status]:
        learner.put(KEYS.status("learner", "learner-1"), status)
        return statuses

    wait_until("the learner's status at the monitor", published, 30)
    assert statuses[0].service == "learner" and statuses[0].counters["env_steps"] == 5.0


@pytest.mark.process
def test_dcrl_status_with_the_monitor_config_sees_every_role_through_the_secured_router(network, processes):
    publishers = {role: network.client(role) for role in ("learner", "curriculum", "actor")}
    stop = threading.Event()

    def report() -> None:  # each role's status, about 2 Hz, as its service would
        while not stop.wait(0.5):
            for role, session in publishers.items():
                counters = {"env_steps": 100.0, "policy_version": 3.0} if role != "curriculum" else {}
                session.put(KEYS.status(role, "0"), encode_status(Status(role, "0", time.time(), counters)))

    reporter = threading.Thread(target=report, daemon=True)
    reporter.start()
    try:
        command = [sys.executable, "-m", "dcrl", "status", "--run", RUN, "--once", "--json", "--wait", "3",
                   "--zenoh-config", str(network.secrets / "monitor.json5")]  # fmt: skip
        result = processes.run(command, timeout=120)
    finally:
        stop.set()
        reporter.join()
        network.release(*publishers.values())
    assert result.returncode == 0, f"{result.stdout}\n{result.stderr}"
    view = json.loads(result.stdout)
    assert view["healthy"] is True
    assert {row["service"]: row["present"] for row in view["services"]} == dict.fromkeys(publishers, True)


def refused(network: Network, config: dict[str, Any]) -> None:
    with pytest.raises(SessionError):  # the session does not open
        network.client("monitor", config)


def without_certificate(config: dict[str, Any]) -> dict[str, Any]:
    """`config` as a client without a certificate of its own writes it (it still checks the router's)."""
    tls = config["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    tls["enable_mtls"] = False
    return config


@pytest.mark.process
def test_anonymous_clients_are_refused(network):
    plain = network.config("monitor")
    plain["connect"]["endpoints"] = [f"tcp/127.0.0.1:{network.port}"]
    plain["transport"]["link"] = {}
    plain["transport"]["auth"] = {}
    refused(network, plain)
    no_certificate = without_certificate(network.config("monitor"))
    no_certificate["transport"]["auth"] = {}
    refused(network, no_certificate)


@pytest.mark.process
def test_the_password_without_the_certificate_is_refused(network):
    refused(network, without_certificate(network.config("learner")))


@pytest.mark.process
def test_a_certificate_without_its_password_is_refused(network):
    for auth in ({}, {"usrpwd": {"user": "monitor", "password": "guessed"}}):
        config = network.config("monitor")
        config["transport"]["auth"] = auth
        refused(network, config)


@pytest.mark.process
def test_a_certificate_of_another_ca_is_refused(network, tmp_path):
    impostor = issue(make_ca(RUN), common_name(RUN, "learner"))  # the right name, the wrong signer
    (tmp_path / "impostor.pem").write_bytes(impostor.certificate_pem())
    (tmp_path / "impostor.key").write_bytes(impostor.key_pem())
    config = network.config("learner")
    config["transport"]["link"]["tls"]["connect_certificate"] = str(tmp_path / "impostor.pem")
    config["transport"]["link"]["tls"]["connect_private_key"] = str(tmp_path / "impostor.key")
    refused(network, config)
    assert network.client("learner") is not None  # the genuine learner still gets in


@pytest.mark.process
def test_a_client_does_not_trust_a_router_of_another_ca(network, tmp_path):
    (tmp_path / "other-ca.pem").write_bytes(make_ca(RUN).certificate_pem())
    config = network.config("monitor")
    config["transport"]["link"]["tls"]["root_ca_certificate"] = str(tmp_path / "other-ca.pem")
    refused(network, config)
    renamed = network.config("monitor")
    renamed["connect"]["endpoints"] = [f"tls/localhost:{network.port}"]  # not a name in the router's certificate
    refused(network, renamed)


@pytest.mark.process
def test_a_client_cannot_read_the_router_admin_space(network):
    port = free_loopback_port()
    router_config = config_of(network.secrets / "router.json5")
    router_config["adminspace"] = {"enabled": True, "permissions": {"read": True, "write": True}}
    router_config["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    path = network.folder / "router-with-admin-space.json5"
    path.write_text(json.dumps(router_config))
    router = network.track(open_session(SessionConfig(mode="router", config_file=path)))
    admin = f"@/{router.info.zid()}/**"
    assert list(router.get(admin, timeout=5.0)), "the admin space is on: the router itself reads it"
    client_config = network.config("actor")
    client_config["connect"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    actor = network.client("actor", client_config)
    assert list(actor.get(admin, timeout=5.0)) == []


# --- a secured run, end to end --------------------------------------------------------------------------------------


def test_a_secured_run_trains_end_to_end_through_the_router(processes: ProcessOwner, tmp_path):
    port = free_loopback_port()
    secrets = initialized(tmp_path / "secrets", port)
    # FetchReach, 600 env steps in two epochs: the learner's stop at the budget ends the run.
    config = quick_config(total_env_steps=600, eval_every_env_steps=300)
    (tmp_path / "config.json").write_text(json.dumps(config.to_dict()))
    logs = tmp_path / "logs"
    logs.mkdir()

    def details() -> str:
        return "\n".join(f"--- {log.name}\n{log.read_text()[-3000:]}" for log in sorted(logs.glob("*.log")))

    def dcrl(name: str, *arguments: str):
        return processes.start([sys.executable, "-m", "dcrl", *arguments], log=logs / f"{name}.log")

    router = dcrl("router", "router", "--zenoh-config", str(secrets / "router.json5"))
    wait_until("the router to listen", lambda: router.poll() is not None or accepts(port), 120, details)
    assert router.poll() is None, details()
    statuses: dict[tuple[str, str], dict[str, float]] = {}
    with open_session(SessionConfig(config_file=secrets / "monitor.json5")) as monitor:

        def keep(sample: zenoh.Sample) -> None:
            status = decode_status(sample.payload.to_bytes())
            statuses[(status.service, status.instance)] = status.counters

        monitor.declare_subscriber(KEYS.all_status, keep)

        def service(role: str, *extra: str):
            config = ["--config", str(tmp_path / "config.json"), "--zenoh-config", str(secrets / f"{role}.json5")]
            return dcrl(role, role, *config, "--run", RUN, *extra)

        services = {
            "curriculum": service("curriculum"),
            "learner": service("learner", "--run-dir", str(tmp_path / "run")),
            "actor": service("actor", "--n", "1", "--first-id", "0"),
        }
        seen: dict[tuple[str, str], float] = {}

        def finished() -> bool:
            for (service, _), counters in list(statuses.items()):
                for name, value in counters.items():
                    seen[(service, name)] = max(value, seen.get((service, name), value))
            return all(process.poll() is not None for process in services.values())

        wait_until("the learner's stop at the budget", finished, 180, details)
    assert {name: process.returncode for name, process in services.items()} == dict.fromkeys(services, 0), details()
    rows = read_metrics(tmp_path / "run")
    assert [row["env_steps"] for row in rows] == [300, 600], details()
    # Through the router and its access control: episodes reached the learner and the curriculum, weights and the
    # curriculum reached the actor, and the monitor read every service's status.
    assert seen[("learner", "episodes")] >= 12 and seen[("curriculum", "episodes")] >= 1, seen
    assert seen[("actor", "policy_version")] >= 2, seen
    assert seen.get(("actor", "curriculum_version"), -1) >= 1 or rows[-1]["exploration_fraction"] > 0, seen
