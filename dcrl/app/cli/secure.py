"""`dcrl secure init`: the files of a secured deployment (dcrl/app/security/), written from the command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dcrl.app.cli.shared_options import RunName, fail
from dcrl.core.errors import ConfigError

secure_app = typer.Typer(
    no_args_is_help=True, help="A secured deployment: mutual TLS, passwords and access control on the router."
)


@secure_app.command("init")
def secure_init(
    directory: Annotated[Path, typer.Argument(help="Folder for the files; created, readable by its owner only.")],
    router: Annotated[
        list[str],
        typer.Option(
            "--router", help="Endpoint the services dial, tls/HOST:PORT; repeat for more names of the router."
        ),
    ],
    run: RunName = "default",
    listen: Annotated[
        list[str] | None, typer.Option("--listen", help="The router's listen endpoint [default: tls/0.0.0.0:PORT].")
    ] = None,
    ca_cert: Annotated[
        Path | None,
        typer.Option("--ca-cert", help="An existing CA's PEM certificate, with --ca-key [default: a new CA]."),
    ] = None,
    ca_key: Annotated[Path | None, typer.Option("--ca-key", help="That CA's unencrypted PEM private key.")] = None,
    files_at: Annotated[
        str | None,
        typer.Option(
            "--files-at",
            help="Where the services will find the folder, e.g. /run/secrets in a container [default: its path].",
        ),
    ] = None,
    days: Annotated[int, typer.Option("--days", min=1, help="Days the certificates are valid.")] = 365,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace the secrets already in the folder.")] = False,
) -> None:
    """Write a CA, a certificate and password per role and the Zenoh configs of a secured run's router and services."""
    from pathlib import PurePosixPath

    from dcrl.app.security.certificates import load_ca
    from dcrl.app.security.deployment import host_files, init_secrets, start_commands

    if (ca_cert is None) != (ca_key is None):
        raise fail("--ca-cert and --ca-key go together: give both to use an existing CA, or neither to make one")
    try:
        ca = load_ca(ca_cert, ca_key) if ca_cert is not None and ca_key is not None else None
        written = init_secrets(
            directory, run, router, listen or (), PurePosixPath(files_at) if files_at else None, ca, days, overwrite
        )
    except ConfigError as error:
        raise fail(str(error)) from None
    typer.echo(f"secured run {run!r}: wrote {directory}, private files readable by their owner only")
    if written.new_ca:
        typer.echo(f"{directory / 'ca.key'} signs certificates for any role: keep it off the service machines")
    typer.echo("copy to each machine only what it needs:")
    for line in host_files(written):
        typer.echo(f"  {line}")
    typer.echo("start:")
    for line in start_commands(written):
        typer.echo(f"  {line}")
