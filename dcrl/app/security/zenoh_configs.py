"""The zenoh configs of a secured run: the router's, and each role's as a client of it; TLS links only, both sides
authenticated by certificate and the roles by password, no multicast."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from dcrl.app.security.access import ROUTER, Role, user_name
from dcrl.app.security.folder import Files
from dcrl.core.errors import ConfigError
from dcrl.protocol.session import check_endpoint


def router_host(endpoint: str) -> str:
    """The host of a router endpoint tls/<host>:<port>: a name the router's certificate must carry."""
    tls_endpoint(endpoint, "router")
    address = endpoint.partition("/")[2].split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0]
    return host.removeprefix("[").removesuffix("]").split("%", 1)[0]


def tls_endpoint(endpoint: str, what: str) -> str:
    """`endpoint`, a valid tls/<host>:<port>; else ConfigError naming it as the `what` endpoint."""
    check_endpoint(endpoint)
    if not endpoint.startswith("tls/"):
        raise ConfigError(f"{what} endpoint {endpoint!r}: a secured run uses TLS only; allowed: tls/<host>:<port>")
    return endpoint


def _secured_config(
    files: Files, mode: str, endpoints: dict[str, Any], tls: Mapping[str, Any], usrpwd: Mapping[str, str]
) -> dict[str, Any]:
    """What every config of a secured run shares: TLS links only, both sides authenticated, no multicast."""
    return {
        "mode": mode,
        **endpoints,
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(files.ca_certificate),
                    **tls,
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            },
            "auth": {"usrpwd": dict(usrpwd)},
        },
    }


def router_config(files: Files, listen: Sequence[str], acl: Mapping[str, Any]) -> dict[str, Any]:
    """The router's zenoh config: TLS links only, a client certificate required, the password dictionary, `acl`."""
    tls = {"listen_certificate": str(files.certificate(ROUTER)), "listen_private_key": str(files.key(ROUTER))}
    return {
        **_secured_config(
            files,
            "router",
            {"listen": {"endpoints": [tls_endpoint(endpoint, "listen") for endpoint in listen]}},
            tls,
            {"dictionary_file": str(files.passwords)},
        ),
        "access_control": dict(acl),
    }


def client_config(files: Files, role: Role, routers: Sequence[str], password: str) -> dict[str, Any]:
    """`role`'s zenoh config: a client of the router over TLS, with its certificate, user name and password."""
    tls = {
        "connect_certificate": str(files.certificate(role)),
        "connect_private_key": str(files.key(role)),
        "verify_name_on_connect": True,  # the router's certificate must name the host dialled
    }
    return _secured_config(
        files,
        "client",
        {"connect": {"endpoints": [tls_endpoint(endpoint, "router") for endpoint in routers]}},
        tls,
        {"user": user_name(role), "password": password},
    )


def to_json(config: Mapping[str, Any]) -> bytes:
    """A zenoh config as JSON text, which json5 readers (zenoh's) accept."""
    return (json.dumps(config, indent=2) + "\n").encode()
