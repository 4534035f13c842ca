"""Zenoh sessions for dcrl services: a typed `SessionConfig`, the `zenoh.Config` built from it, and publisher QoS.

Default (nothing configured): peer mode on loopback without multicast. Every process listens on the rendezvous
endpoint tcp/127.0.0.1:<loopback_port> (the first process to start gets it; for the others the bind fails and is
ignored), also listens on tcp/127.0.0.1:0 (a port of its own that gossip advertises), and connects to the
rendezvous. Gossip then tells each peer the others' own ports and the peers connect to each other directly, so
the mesh outlives the process that holds the rendezvous; peers keep retrying the rendezvous, so the next process to
start takes the port over and the others connect to it. protocol/README.md records the measurements behind this.

Precedence: zenoh's defaults < the config file (explicit `config_file`, else $ZENOH_CONFIG) < the fields set here.
A field left at None or empty keeps the file's value; with neither, the dcrl default above applies. Settings that
SessionConfig does not cover (TLS, authentication, shared memory) belong in the config file.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from dcrl.core.errors import ConfigError

SessionMode = Literal["peer", "client", "router"]
MODES: tuple[SessionMode, ...] = ("peer", "client", "router")
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic")
DEFAULT_LOOPBACK_PORT = 7447
"""Zenoh's usual port: a zenohd router already listening there on this machine becomes the rendezvous."""
CONFIG_FILE_ENV = "ZENOH_CONFIG"
"""zenoh's own variable for a config file path (zenoh.Config.DEFAULT_CONFIG_PATH_ENV)."""
WIRE_ENCODING = "application/msgpack"
"""The encoding dcrl publishers announce; informative only, receivers rely on the message's own fields."""

# <protocol>/<host>:<port>, then zenoh's optional ?<metadata> and #<config> parts (e.g. "#iface=eth0").
_ENDPOINT = re.compile(
    r"(?P<protocol>[a-z]+)/"
    r"(?P<host>\[[0-9A-Fa-f:.]+(%[A-Za-z0-9]+)?\]|[A-Za-z0-9.-]+)"  # [IPv6 with optional %zone], IPv4 or host name
    r":(?P<port>[0-9]{1,5})"
    r"(?P<extra>[?#]\S*)?"
)


def check_endpoint(endpoint: str) -> str:
    """`endpoint` if it reads <tcp|udp|tls|quic>/<host>:<port>, else ConfigError saying what is allowed."""
    allowed = "<protocol>/<host>:<port> with protocol tcp, udp, tls or quic, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447"
    match = _ENDPOINT.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if match is None:
        raise ConfigError(f"zenoh endpoint {endpoint!r} is not valid; allowed: {allowed}")
    if match["protocol"] not in ENDPOINT_PROTOCOLS:
        raise ConfigError(f"zenoh endpoint {endpoint!r} uses protocol {match['protocol']!r}; allowed: {allowed}")
    if int(match["port"]) > 65535:
        raise ConfigError(f"zenoh endpoint {endpoint!r} has port {match['port']}; allowed: 0 to 65535")
    return endpoint


@dataclass(frozen=True)
class SessionConfig:
    """How a service joins the Zenoh network; the defaults make every process of one machine find the others."""

    mode: SessionMode | None = None
    """None: the config file's mode, else "peer"."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to; replace the file's when given."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on; replace the file's when given."""
    multicast_scouting: bool | None = None
    """None: the config file's setting, else off (multicast is unreliable in containers and CI)."""
    config_file: Path | None = None
    """A zenoh json5 config file; None: $ZENOH_CONFIG when set, else none."""
    loopback_port: int = DEFAULT_LOOPBACK_PORT
    """Used only when no endpoint is configured anywhere: the peers' rendezvous, a client's router, a router's port."""
    connect_timeout_ms: int | None = None
    """None: zenoh's default (a client fails at once without a router); -1 waits for ever."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"zenoh mode {self.mode!r}; allowed: {', '.join(MODES)}")
        # Tuples keep the frozen config hashable and safe to share; lists from a CLI or a dict are accepted.
        object.__setattr__(self, "connect", tuple(check_endpoint(e) for e in _as_sequence("connect", self.connect)))
        object.__setattr__(self, "listen", tuple(check_endpoint(e) for e in _as_sequence("listen", self.listen)))
        if self.config_file is not None:
            object.__setattr__(self, "config_file", Path(self.config_file))
        if isinstance(self.loopback_port, bool) or not isinstance(self.loopback_port, int):
            raise ConfigError(f"zenoh loopback_port {self.loopback_port!r}; allowed: an integer from 1 to 65535")
        if not 1 <= self.loopback_port <= 65535:
            raise ConfigError(f"zenoh loopback_port {self.loopback_port}; allowed: 1 to 65535")
        timeout = self.connect_timeout_ms
        if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, int) or timeout < -1):
            raise ConfigError(f"zenoh connect_timeout_ms {timeout!r}; allowed: -1 (wait for ever) or an integer >= 0")


def _as_sequence(name: str, endpoints: Any) -> tuple[Any, ...]:
    if isinstance(endpoints, str) or not isinstance(endpoints, list | tuple):
        raise ConfigError(f"zenoh {name} endpoints must be a list of endpoint strings, got {endpoints!r}")
    return tuple(endpoints)


def config_file_path(config: SessionConfig, environ: Mapping[str, str] | None = None) -> Path | None:
    """The config file in force: the explicit one, else $ZENOH_CONFIG, else None."""
    if config.config_file is not None:
        return config.config_file
    value = (os.environ if environ is None else environ).get(CONFIG_FILE_ENV, "")
    return Path(value) if value else None


def build_zenoh_config(config: SessionConfig, environ: Mapping[str, str] | None = None) -> zenoh.Config:
    """The zenoh.Config for `config`: the config file's settings (if any), then dcrl's settings on top."""
    path = config_file_path(config, environ)
    if path is None:
        zenoh_config = zenoh.Config()
    else:
        try:
            zenoh_config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as error:
            raise ConfigError(f"cannot load the zenoh config file {str(path)!r}: {error}") from None
    for key, value in session_settings(config, zenoh_config).items():
        try:
            zenoh_config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as error:
            raise ConfigError(f"zenoh rejects the setting {key} = {json.dumps(value)}: {error}") from None
    return zenoh_config


def session_settings(config: SessionConfig, base: zenoh.Config) -> dict[str, Any]:
    """The settings dcrl applies on top of `base` (zenoh's defaults or a loaded file), as config path -> value."""
    defaults = zenoh.Config()
    file_mode = json.loads(base.get_json("mode"))
    file_multicast = json.loads(base.get_json("scouting/multicast/enabled"))
    # An endpoint list equal to zenoh's built-in default was not configured by anyone.
    file_listens = base.get_json("listen/endpoints") != defaults.get_json("listen/endpoints")
    file_connects = base.get_json("connect/endpoints") != defaults.get_json("connect/endpoints")

    mode: SessionMode = config.mode or file_mode or "peer"
    multicast = config.multicast_scouting if config.multicast_scouting is not None else bool(file_multicast)
    settings: dict[str, Any] = {"mode": mode, "scouting/multicast/enabled": multicast}
    if config.listen:
        settings["listen/endpoints"] = list(config.listen)
    if config.connect:
        settings["connect/endpoints"] = list(config.connect)
    listens = bool(config.listen) or file_listens
    connects = bool(config.connect) or file_connects

    loopback = f"tcp/127.0.0.1:{config.loopback_port}"
    if mode == "peer" and not listens and not connects and not multicast:
        settings["listen/endpoints"] = [loopback, "tcp/127.0.0.1:0"]
        # Only the first process can bind the rendezvous port; the others must open anyway (zenoh's peer default
        # is to fail) and reach the rendezvous through their connect endpoint instead.
        settings["listen/exit_on_failure"] = False
        settings["connect/endpoints"] = [loopback]
    elif mode == "client" and not connects:
        settings["connect/endpoints"] = [loopback]
    elif mode == "router" and not listens:
        settings["listen/endpoints"] = [loopback]

    if config.connect_timeout_ms is not None:
        settings["connect/timeout_ms"] = config.connect_timeout_ms
    return settings


class SessionError(RuntimeError):
    """Zenoh could not open a session with the given configuration."""


def open_session(config: SessionConfig, environ: Mapping[str, str] | None = None) -> zenoh.Session:
    """An open zenoh.Session; close it explicitly (`with open_session(...) as session:` or `session.close()`)."""
    zenoh_config = build_zenoh_config(config, environ)
    try:
        return zenoh.open(zenoh_config)
    except zenoh.ZError as error:
        mode = json.loads(zenoh_config.get_json("mode"))

        def endpoints(kind: str) -> str:
            value = json.loads(zenoh_config.get_json(f"{kind}/endpoints"))
            # zenoh may list them per mode ({"router": [...], "peer": [...]}): this mode's are the ones in force.
            return ", ".join(value.get(mode, []) if isinstance(value, dict) else value) or "none"

        if mode == "client":  # a client fails at once when none of its routers answers
            message = f"cannot open a zenoh session: no zenoh router reachable at {endpoints('connect')}"
            raise SessionError(message) from None
        detail = re.sub(r"\s*at \S+\.rs:\d+\.?", "", str(error)).strip()  # without zenoh's Rust source locations
        raise SessionError(
            f"cannot open a zenoh session (mode {mode}, listen {endpoints('listen')}, "
            f"connect {endpoints('connect')}): {detail}"
        ) from None


@dataclass(frozen=True)
class PublisherQoS:
    """Quality of service of one kind of publication; README's QoS table lists which kind uses which."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    reliability: zenoh.Reliability
    express: bool


# Weights, episodes and the curriculum must arrive: DROP can lose large messages (100 KB to 10 MB) under load,
# so they BLOCK the publisher instead. Status and metrics are periodic; the next one replaces a lost one.
EPISODE_QOS = PublisherQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, zenoh.Reliability.RELIABLE, False)
POLICY_QOS = PublisherQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH, zenoh.Reliability.RELIABLE, False)
CURRICULUM_QOS = PublisherQoS(
    zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH, zenoh.Reliability.RELIABLE, False
)
TEST_RESULT_QOS = PublisherQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, zenoh.Reliability.RELIABLE, False)
STATUS_QOS = PublisherQoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_LOW, zenoh.Reliability.RELIABLE, False)
METRICS_QOS = PublisherQoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_LOW, zenoh.Reliability.RELIABLE, False)
# express: sent at once, not batched, so a stop is not held behind a batch of episodes.
STOP_QOS = PublisherQoS(
    zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, zenoh.Reliability.RELIABLE, True
)


def declare_publisher(session: zenoh.Session, key: str, qos: PublisherQoS) -> zenoh.Publisher:
    """A publisher on `key` with the QoS of its kind of message and dcrl's wire encoding."""
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding(WIRE_ENCODING),
        congestion_control=qos.congestion_control,
        priority=qos.priority,
        reliability=qos.reliability,
        express=qos.express,
    )
