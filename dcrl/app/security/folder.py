"""The folder of a secured run: the names of its files, and how a private or a public one is written."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path, PurePath

from dcrl.app.security.access import ROUTER

PASSWORDS_FILE = "passwords.txt"
"""The router's user:password dictionary, one line per role."""
PRIVATE_MODE = 0o600
"""Private keys, the password dictionary and the role configs (they hold a password): readable by the owner only."""
PUBLIC_MODE = 0o644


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


def write_private(path: Path, data: bytes) -> None:
    """Write `data` to a file only its owner can read, from the first byte on."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE_MODE)
    with os.fdopen(descriptor, "wb") as file:
        os.fchmod(file.fileno(), PRIVATE_MODE)  # a file that existed keeps its old mode through O_CREAT
        file.write(data)


def write_public(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    path.chmod(PUBLIC_MODE)
