"""`dcrl secure init`'s work: a secured run's CA, certificates, passwords and zenoh configs written into one folder,
and, for a person, which files go to which machine and how each is started."""

from __future__ import annotations

import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath

from dcrl.app.security.access import ROUTER, Role, access_control, common_name, user_name
from dcrl.app.security.certificates import LEAF_DAYS, Credential, check_days, issue, make_ca
from dcrl.app.security.folder import Files, write_private, write_public
from dcrl.app.security.zenoh_configs import client_config, router_config, router_host, tls_endpoint, to_json
from dcrl.core.errors import ConfigError
from dcrl.protocol.keys import Keys


@dataclass(frozen=True)
class Written:
    """What `init_secrets` wrote."""

    directory: Path
    files: Files
    """The same files as the services see them (`files_at`)."""
    run: str
    routers: tuple[str, ...]
    listen: tuple[str, ...]
    new_ca: bool


def init_secrets(
    directory: Path,
    run: str,
    routers: Sequence[str],
    listen: Sequence[str] = (),
    files_at: PurePath | None = None,
    ca: Credential | None = None,
    days: int = LEAF_DAYS,
    overwrite: bool = False,
) -> Written:
    """Write a secured run's CA (a new one unless `ca`), certificates, passwords and zenoh configs into `directory`.

    `routers`: the endpoints the clients dial, tls/<host>:<port>; the router's certificate names each host.
    `listen`: the router's listen endpoints; default tls/0.0.0.0 on the port of the first of `routers`.
    `files_at`: where the services find `directory` (a container's mount point); default its absolute path.
    Nothing is written when a check fails; files already there are replaced only with `overwrite`.
    """
    keys = Keys(run)
    for name in (ROUTER, "ca", *Role):
        common_name(run, name)  # a run name too long for a certificate is refused before anything is written
    if not routers:
        raise ConfigError("a secured run needs the endpoint its services dial: --router tls/<host>:<port>")
    hosts = [router_host(endpoint) for endpoint in routers]
    port = routers[0].split("?", 1)[0].split("#", 1)[0].rsplit(":", 1)[1]
    listen = tuple(tls_endpoint(endpoint, "listen") for endpoint in listen) or (f"tls/0.0.0.0:{port}",)
    check_days(days)
    directory = Path(directory)
    local = Files(directory)
    files = Files(files_at if files_at is not None else directory.resolve())
    targets = {path for name in (ROUTER, *Role) for path in local.needed_by(name)}
    if ca is None:
        targets.add(local.ca_key)
    existing = sorted(str(path) for path in targets if Path(path).exists())
    if existing and not overwrite:
        shown = ", ".join(existing[:3]) + (", ..." if len(existing) > 3 else "")
        raise ConfigError(
            f"{directory} already holds secrets ({shown}); pass --overwrite to replace them (every service then "
            "needs its new files), or choose another folder"
        )

    authority = ca if ca is not None else make_ca(run)
    directory.mkdir(parents=True, exist_ok=True)
    directory.chmod(0o700)
    # Git ignores everything in the folder, this file too: secrets next to a checkout never land in a commit.
    (directory / ".gitignore").write_text("*\n")
    write_public(Path(local.ca_certificate), authority.certificate_pem())
    if ca is None:
        write_private(Path(local.ca_key), authority.key_pem())
    router = issue(authority, common_name(run, ROUTER), hosts, days)
    write_public(Path(local.certificate(ROUTER)), router.certificate_pem())
    write_private(Path(local.key(ROUTER)), router.key_pem())
    # 32 random bytes each; URL-safe base64 has no ':' or white space, which the dictionary's lines cannot hold.
    passwords = {role: secrets.token_urlsafe(32) for role in Role}
    dictionary = "".join(f"{user_name(role)}:{password}\n" for role, password in passwords.items())
    write_private(Path(local.passwords), dictionary.encode())
    write_public(Path(local.config(ROUTER)), to_json(router_config(files, listen, access_control(keys))))
    for role in Role:
        credential = issue(authority, common_name(run, role), days=days)
        write_public(Path(local.certificate(role)), credential.certificate_pem())
        write_private(Path(local.key(role)), credential.key_pem())
        # The role's config holds its password: private too.
        write_private(Path(local.config(role)), to_json(client_config(files, role, routers, passwords[role])))
    return Written(directory, files, run, tuple(routers), listen, ca is None)


def start_commands(written: Written) -> list[str]:
    """How to start the router and each role with what `init_secrets` wrote: lines for a person to read."""
    files, keys = written.files, Keys(written.run)

    def flags(role: Role) -> str:
        return f"--run {written.run} --zenoh-config {files.config(role)}"

    return [
        f"router      dcrl router --zenoh-config {files.config(ROUTER)}   (or zenohd -c {files.config(ROUTER)})",
        f"learner     dcrl learner {flags(Role.LEARNER)} --env ENV --run-dir RUN_DIR",
        f"curriculum  dcrl curriculum {flags(Role.CURRICULUM)} --env ENV",
        f"actor       dcrl actor {flags(Role.ACTOR)} --env ENV --n N --first-id ID",
        f"operator    any Zenoh client opened with {files.config(Role.OPERATOR)}: reads status, metrics and presence, "
        f"may put a stop message on {keys.stop}",
        f"monitor     dcrl status {flags(Role.MONITOR)}   (or any Zenoh client opened with it: reads "
        f"{keys.all_status} and {keys.all_metrics}, nothing else)",
    ]


def host_files(written: Written) -> list[str]:
    """Which files go to which machine (each gets only its own key and password), as lines for a person to read."""
    return [
        f"{name:<11} {' '.join(Path(path).name for path in written.files.needed_by(name))}" for name in (ROUTER, *Role)
    ]
