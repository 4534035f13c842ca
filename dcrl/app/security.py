"""A secured deployment: a CA, a certificate and a password per role, and the Zenoh configs of a run's router and roles.

A secured run goes through one router, and every service is a client of it, so every message passes the router's
checks. Three layers, all zenoh's own (docs/security.md says what this module relies on):

- mutual TLS: the router accepts only TLS links whose client certificate was signed by the run's CA, and clients
  accept only a router whose certificate the CA signed for the host they dial;
- user and password (`transport/auth/usrpwd`): each role has a random password, the router holds the dictionary;
- access control (`access_control` on the router): each role is a subject identified by its certificate's common
  name AND its user name, and may send and receive only what its part of protocol/keys.py needs; everything else
  is denied.

Roles: `learner`, `curriculum`, `actor` (every actor shares one identity), `operator` (the launcher or a person's
tool: watches status, metrics and presence and may stop the run) and `monitor` (reads status and metrics, nothing
else).

The certificates are made with the `cryptography` package: it is the well-kept standard for X.509 in Python, and
openssl's command line is not on every machine.
"""

from __future__ import annotations

import datetime
import enum
import ipaddress
import json
import os
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from dcrl.core.errors import ConfigError
from dcrl.protocol.keys import Keys, Service
from dcrl.protocol.session import check_endpoint


class Role(enum.StrEnum):
    """Who a client of a secured run is: each role has its own certificate, password, config and permissions."""

    LEARNER = "learner"
    CURRICULUM = "curriculum"
    ACTOR = "actor"
    OPERATOR = "operator"
    MONITOR = "monitor"


ROUTER = "router"
"""The router's certificate and config files are named after it (router.pem, router.key, router.json5)."""
CA_DAYS = 3650
LEAF_DAYS = 365
PASSWORDS_FILE = "passwords.txt"
"""The router's user:password dictionary, one line per role."""
PRIVATE_MODE = 0o600
"""Private keys, the password dictionary and the role configs (they hold a password): readable by the owner only."""
PUBLIC_MODE = 0o644
_COMMON_NAME_LIMIT = 64  # RFC 5280's upper bound of a common name
_CLOCK_SKEW = datetime.timedelta(minutes=5)  # certificates are valid from a little before now: clocks differ


def common_name(run: str, role: str) -> str:
    """The common name of `role`'s certificate in run `run`: the subject the router's access control knows it by."""
    name = f"dcrl/{run}/{role}"
    if len(name) > _COMMON_NAME_LIMIT:
        longest = _COMMON_NAME_LIMIT - len(f"dcrl//{Role.CURRICULUM}")
        raise ConfigError(
            f"run name {run!r} is too long for a certificate's common name ({name!r} has {len(name)} characters, "
            f"at most {_COMMON_NAME_LIMIT}); a secured run's name has at most {longest} characters"
        )
    return name


def user_name(role: Role) -> str:
    """The user name of `role` in the router's password dictionary."""
    return role.value


# --- what each role may do ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grants:
    """What one role does on the network, as key expressions; its access-control rules are derived from these."""

    publish: tuple[str, ...] = ()
    """Keys it puts on."""
    subscribe: tuple[str, ...] = ()
    """Key expressions it declares subscribers on (and so receives puts on)."""
    serve: tuple[str, ...] = ()
    """Keys of its queryables (it declares them and replies on them)."""
    query: tuple[str, ...] = ()
    """Selectors it sends queries on (and so receives replies on)."""
    tokens: tuple[str, ...] = ()
    """Liveliness tokens it declares."""
    watch: tuple[str, ...] = ()
    """Liveliness key expressions it subscribes to or queries."""


def role_grants(keys: Keys, role: Role) -> Grants:
    """The grants of `role` in the run of `keys`: exactly what the key table of protocol/keys.py gives it."""
    root = keys.root

    def own(service: Service) -> tuple[str, str]:
        """Every service publishes its own status and metrics (any instance)."""
        return f"{root}/status/{service}/*", f"{root}/metrics/{service}/*"

    def presence(service: Service) -> str:
        return f"{root}/presence/{service}/*"

    if role is Role.LEARNER:
        return Grants(
            publish=(keys.policy, keys.credits, keys.test_results, keys.stop, *own(Service.LEARNER)),
            subscribe=(keys.all_episodes, keys.curriculum, keys.stop),
            serve=(keys.latest_policy,),
            query=(keys.latest_curriculum,),
            tokens=(presence(Service.LEARNER),),
            watch=(presence(Service.CURRICULUM),),  # a departed curriculum's goals are no longer augmented with
        )
    if role is Role.CURRICULUM:
        return Grants(
            publish=(keys.curriculum, *own(Service.CURRICULUM)),
            subscribe=(keys.all_episodes, keys.test_results, keys.stop),
            serve=(keys.latest_curriculum,),
            tokens=(presence(Service.CURRICULUM),),
        )
    if role is Role.ACTOR:
        return Grants(
            publish=(f"{root}/episodes/*", *own(Service.ACTOR)),
            subscribe=(keys.policy, keys.curriculum, keys.credits, keys.stop),
            query=(keys.latest_query,),
            tokens=(presence(Service.ACTOR),),
            # A departed curriculum's goals are no longer pursued; the live learner's incarnation is followed.
            watch=(presence(Service.CURRICULUM), presence(Service.LEARNER)),
        )
    if role is Role.OPERATOR:
        return Grants(
            publish=(keys.stop, *own(Service.LAUNCHER)),
            subscribe=(keys.all_status, keys.all_metrics, keys.stop),
            tokens=(presence(Service.LAUNCHER),),
            watch=(keys.all_presence,),
        )
    if role is Role.MONITOR:
        return Grants(subscribe=(keys.all_status, keys.all_metrics))
    raise ConfigError(f"unknown role {role!r}; allowed: {', '.join(Role)}")


# --- the router's access control ------------------------------------------------------------------------------------


def _unique(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _intersecting(ours: Sequence[str], theirs: Iterable[str]) -> list[str]:
    """Those of `theirs` that intersect one of `ours` (zenoh's own key-expression matching)."""
    mine = [zenoh.KeyExpr(key) for key in ours]
    return _unique(key for key in theirs if any(zenoh.KeyExpr(key).intersects(own) for own in mine))


def role_rules(role: Role, grants: Mapping[Role, Grants]) -> list[dict[str, Any]]:
    """The access-control rules of `role`, given every role's grants.

    Ingress (what the router accepts from the role) is the role's own grants. Egress (what the router forwards to
    it) is what it subscribed to, replies to its queries, the queries of others that reach its queryables, the
    liveliness it watches, and the declarations of others' subscribers and queryables that match what it publishes
    or queries (declarations carry no data; a client learns from them that someone listens).
    """
    mine = grants[role]
    others = [g for r, g in grants.items() if r is not role]
    ingress = {
        "put": list(mine.publish),
        "declare_subscriber": list(mine.subscribe),
        "declare_queryable": list(mine.serve),
        "reply": list(mine.serve),
        "query": list(mine.query),
        "liveliness_token": list(mine.tokens),
        "declare_liveliness_subscriber": list(mine.watch),
        "liveliness_query": list(mine.watch),
    }
    egress = {
        "put": list(mine.subscribe),
        "reply": list(mine.query),
        "query": _intersecting(mine.serve, (q for g in others for q in g.query)),
        "liveliness_token": list(mine.watch),
        "declare_subscriber": _intersecting(mine.publish, (s for g in others for s in g.subscribe)),
        "declare_queryable": _intersecting(mine.query, (s for g in others for s in g.serve)),
    }
    rules = []
    for flow, messages in (("ingress", ingress), ("egress", egress)):
        for message, key_exprs in messages.items():
            if key_exprs:
                rules.append(
                    {
                        "id": f"{role}-{flow}-{message}",
                        "permission": "allow",
                        "flows": [flow],
                        "messages": [message],
                        "key_exprs": _unique(key_exprs),
                    }
                )
    return rules


def access_control(keys: Keys, roles: Iterable[Role] = tuple(Role)) -> dict[str, Any]:
    """The router's `access_control` section: deny by default, each role allowed what its grants say.

    A role's subject needs both its certificate's common name and its user name: a stolen key without the password,
    or the password without the key, matches no subject and so may do nothing.
    """
    chosen = list(dict.fromkeys(roles))
    grants = {role: role_grants(keys, role) for role in chosen}
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in chosen:
        role_rule_list = role_rules(role, grants)
        rules.extend(role_rule_list)
        subjects.append(
            {"id": role.value, "cert_common_names": [common_name(keys.run, role)], "usernames": [user_name(role)]}
        )
        policies.append({"id": role.value, "rules": [rule["id"] for rule in role_rule_list], "subjects": [role.value]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# --- certificates ---------------------------------------------------------------------------------------------------


SigningKey = ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey
"""A CA's key: ECDSA (the CAs dcrl makes) or RSA (an existing CA)."""


@dataclass(frozen=True)
class Credential:
    """A certificate and its private key."""

    certificate: x509.Certificate
    key: SigningKey

    def certificate_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    def key_pem(self) -> bytes:
        return self.key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )


def _new_key() -> ec.EllipticCurvePrivateKey:
    # ECDSA P-256: small, fast, and accepted by every TLS stack (zenoh's rustls among them).
    return ec.generate_private_key(ec.SECP256R1())


def _name(common: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "dcrl"), x509.NameAttribute(NameOID.COMMON_NAME, common)]
    )


def make_ca(run: str, days: int = CA_DAYS) -> Credential:
    """A new certificate authority for run `run`: signs the router's and every role's certificate."""
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    name = _name(common_name(run, "ca"))
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW)
        .not_valid_after(now + datetime.timedelta(days=_check_days(days)))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(certificate_authority=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Credential(certificate, key)


def _key_usage(certificate_authority: bool) -> x509.KeyUsage:
    """Signatures only; a CA's key also signs certificates and revocation lists."""
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=certificate_authority,
        crl_sign=certificate_authority,
        encipher_only=False,
        decipher_only=False,
    )


def _check_days(days: int) -> int:
    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ConfigError(f"certificate validity of {days!r} days; allowed: an integer >= 1")
    return days


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def issue(ca: Credential, common: str, server_names: Sequence[str] = (), days: int = LEAF_DAYS) -> Credential:
    """A certificate signed by `ca` for `common`; with `server_names` (hosts or IP addresses) also a TLS server's.

    A client certificate is for client authentication only; a server certificate (the router's) names the hosts it
    is reached at, which clients check.
    """
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    not_after = min(now + datetime.timedelta(days=_check_days(days)), ca.certificate.not_valid_after_utc)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common))
        .issuer_name(ca.certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(certificate_authority=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
    )
    if server_names:
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
        builder = builder.add_extension(
            x509.SubjectAlternativeName([_san(host) for host in _unique(server_names)]), critical=False
        )
    builder = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    return Credential(builder.sign(ca.key, hashes.SHA256()), key)


def load_ca(certificate_path: Path, key_path: Path) -> Credential:
    """An existing CA from its PEM certificate and PEM private key; ConfigError saying what is wrong otherwise."""
    hint = "pass the CA's PEM files with --ca-cert and --ca-key, or leave both out to make a new CA"
    for what, path in (("CA certificate", certificate_path), ("CA private key", key_path)):
        if not Path(path).is_file():
            raise ConfigError(f"{what} file {str(path)!r} does not exist; {hint}")
    try:
        certificate = x509.load_pem_x509_certificate(Path(certificate_path).read_bytes())
    except ValueError as error:
        raise ConfigError(f"{str(certificate_path)!r} is not a PEM certificate ({error}); {hint}") from None
    try:
        key = serialization.load_pem_private_key(Path(key_path).read_bytes(), password=None)
    except (ValueError, TypeError) as error:
        raise ConfigError(
            f"{str(key_path)!r} is not an unencrypted PEM private key ({error}); {hint} "
            "(decrypt an encrypted key first: openssl pkey -in KEY -out PLAIN_KEY)"
        ) from None
    if not isinstance(key, ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey):
        raise ConfigError(f"{str(key_path)!r} is a {type(key).__name__}; allowed: an ECDSA or RSA CA key")
    if _public_der(key.public_key()) != _public_der(certificate.public_key()):
        raise ConfigError(
            f"the private key {str(key_path)!r} does not belong to the certificate {str(certificate_path)!r}; {hint}"
        )
    try:
        is_ca = certificate.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    if not is_ca:
        raise ConfigError(f"{str(certificate_path)!r} is not a CA certificate (no basicConstraints CA:TRUE); {hint}")
    if certificate.not_valid_after_utc <= datetime.datetime.now(datetime.UTC):
        raise ConfigError(f"the CA certificate {str(certificate_path)!r} expired on {certificate.not_valid_after_utc}")
    return Credential(certificate, key)


def _public_der(public_key: Any) -> bytes:
    return bytes(public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo))


# --- zenoh configs --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Files:
    """The file names of a secured run under `root`: a folder, or where a container mounts it."""

    root: PurePath

    @property
    def ca_certificate(self) -> PurePath:
        return self.root / "ca.pem"

    @property
    def ca_key(self) -> PurePath:
        return self.root / "ca.key"

    @property
    def passwords(self) -> PurePath:
        return self.root / PASSWORDS_FILE

    def certificate(self, name: str) -> PurePath:
        return self.root / f"{name}.pem"

    def key(self, name: str) -> PurePath:
        return self.root / f"{name}.key"

    def config(self, name: str) -> PurePath:
        return self.root / f"{name}.json5"

    def needed_by(self, name: str) -> tuple[PurePath, ...]:
        """What the router (`name` "router") or a role needs on its machine: never another's key, never the CA's."""
        own = (self.ca_certificate, self.certificate(name), self.key(name), self.config(name))
        return (*own, self.passwords) if name == ROUTER else own


def router_host(endpoint: str) -> str:
    """The host of a router endpoint tls/<host>:<port>: a name the router's certificate must carry."""
    _tls_endpoint(endpoint, "router")
    address = endpoint.partition("/")[2].split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0]
    return host.removeprefix("[").removesuffix("]").split("%", 1)[0]


def _tls_endpoint(endpoint: str, what: str) -> str:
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
            {"listen": {"endpoints": [_tls_endpoint(endpoint, "listen") for endpoint in listen]}},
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
        {"connect": {"endpoints": [_tls_endpoint(endpoint, "router") for endpoint in routers]}},
        tls,
        {"user": user_name(role), "password": password},
    )


def to_json(config: Mapping[str, Any]) -> bytes:
    """A zenoh config as JSON text, which json5 readers (zenoh's) accept."""
    return (json.dumps(config, indent=2) + "\n").encode()


# --- writing it all -------------------------------------------------------------------------------------------------


def write_private(path: Path, data: bytes) -> None:
    """Write `data` to a file only its owner can read, from the first byte on."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE_MODE)
    with os.fdopen(descriptor, "wb") as file:
        os.fchmod(file.fileno(), PRIVATE_MODE)  # a file that existed keeps its old mode through O_CREAT
        file.write(data)


def write_public(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    path.chmod(PUBLIC_MODE)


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
    listen = tuple(_tls_endpoint(endpoint, "listen") for endpoint in listen) or (f"tls/0.0.0.0:{port}",)
    _check_days(days)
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
