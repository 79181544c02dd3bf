"""``umeda deploy``: certificates, node keys and a local SuperLink with SuperNodes.

``umeda deploy local`` starts the Flower deployment runtime on loopback (the same
binaries as on edge boxes), ``umeda deploy stop`` stops exactly what it started,
``umeda deploy certs`` makes the TLS files and SuperNode keys for a real deployment and
``umeda deploy register`` registers SuperNode public keys with a running SuperLink.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from umeda_flwr.deploy import certs
from umeda_flwr.deploy.local import (
    DEFAULT_CONNECTION,
    Deployment,
    DeploymentError,
    restart_superlink,
    start_local,
    stop_local,
)

deploy_app = typer.Typer(
    help="Deployment runtime: a local SuperLink and SuperNodes, TLS files, SuperNode keys.",
    no_args_is_help=True,
)


@deploy_app.command("local")
def deploy_local(
    workdir: Annotated[Path, typer.Option(help="Folder for pids, logs, certificates and keys.")],
    supernodes: Annotated[int, typer.Option(help="Number of SuperNodes (partition i of N).")] = 2,
    tls: Annotated[bool, typer.Option("--tls", help="Serve the SuperLink over TLS.")] = False,
    auth: Annotated[
        bool,
        typer.Option("--auth", help="SuperNode authentication with registered keys (needs --tls)."),
    ] = False,
    connection: Annotated[
        str, typer.Option(help="Name of the SuperLink connection written to config.toml.")
    ] = DEFAULT_CONNECTION,
    database: Annotated[
        Path | None,
        typer.Option(
            help="SQLite file for the SuperLink's state (runs, node IDs, registered keys), "
            "so that `umeda deploy restart` can bring it back; default: in memory."
        ),
    ] = None,
    timeout: Annotated[
        float, typer.Option(help="Seconds to wait until every SuperNode is online.")
    ] = 120.0,
) -> None:
    """Start a SuperLink and N SuperNodes on loopback in the background."""
    if supernodes < 1:
        raise typer.BadParameter(f"must be >= 1, got {supernodes}", param_hint="'--supernodes'")
    if auth and not tls:
        raise typer.BadParameter(
            "needs --tls (Flower refuses SuperNode auth without TLS)", param_hint="'--auth'"
        )
    try:
        deployment = start_local(
            workdir,
            supernodes=supernodes,
            tls=tls,
            auth=auth,
            connection=connection,
            database=database,
            timeout=timeout,
        )
    except (DeploymentError, ValueError) as err:
        typer.echo(f"Error: {err}", err=True)
        raise typer.Exit(code=1) from err
    mode = ("TLS" if tls else "insecure") + (", SuperNode authentication" if auth else "")
    state = f"state in {deployment.database}" if deployment.database else "state in memory"
    mode += f", {state}"
    lines = [
        f"SuperLink on {deployment.address} ({mode}), "
        f"{supernodes} SuperNodes online; records and logs in {deployment.workdir}",
        *(f"  {p.name:<12} pid {p.pid:<8} log {p.log}" for p in deployment.processes),
        f"Connection {connection!r} written to {deployment.flwr_home / 'config.toml'}",
        f"A relative output-dir (default outputs/) is under {deployment.cwd}, where the "
        "SuperLink runs.",
        f"Run:  flwr run . {connection} --stream",
        f"Stop: umeda deploy stop --workdir {deployment.workdir}",
    ]
    typer.echo("\n".join(lines))


@deploy_app.command("stop")
def deploy_stop(
    workdir: Annotated[Path, typer.Option(help="The folder given to `umeda deploy local`.")],
    remove_connection: Annotated[
        bool,
        typer.Option("--remove-connection", help="Also remove the connection from config.toml."),
    ] = False,
) -> None:
    """Stop exactly the processes `umeda deploy local` recorded in WORKDIR."""
    try:
        report = stop_local(workdir, remove_connection=remove_connection)
    except DeploymentError as err:
        typer.echo(f"Error: {err}", err=True)
        raise typer.Exit(code=1) from err
    typer.echo("\n".join(report))
    if any("still running" in line for line in report):
        raise typer.Exit(code=1)


@deploy_app.command("restart")
def deploy_restart(
    workdir: Annotated[Path, typer.Option(help="The folder given to `umeda deploy local`.")],
    timeout: Annotated[
        float, typer.Option(help="Seconds to wait until the SuperNodes are online again.")
    ] = 120.0,
) -> None:
    """Start a stopped or crashed SuperLink again from its database; SuperNodes reconnect."""
    try:
        deployment = Deployment.load(workdir)
        record = restart_superlink(deployment, timeout=timeout)
    except DeploymentError as err:
        typer.echo(f"Error: {err}", err=True)
        raise typer.Exit(code=1) from err
    typer.echo(
        f"SuperLink on {deployment.address} again (pid {record.pid}, state in "
        f"{deployment.database}); its SuperNodes are online under their old IDs.\n"
        "A run it was serving does not go on by itself: submit it again with "
        "--run-config \"resume='<its run folder>'\" (see docs/deployment.md)."
    )


@deploy_app.command("certs")
def deploy_certs(
    directory: Annotated[Path, typer.Argument(help="Output folder (created).")],
    host: Annotated[
        list[str] | None,
        typer.Option(help="Host name or IP of the SuperLink (repeatable); localhost is always in."),
    ] = None,
    supernodes: Annotated[int, typer.Option(help="SuperNode key pairs to make.")] = 0,
    days: Annotated[int, typer.Option(help="Validity of the certificates in days.")] = 365,
) -> None:
    """Make a CA, the SuperLink certificate and SuperNode authentication key pairs."""
    if supernodes < 0:
        raise typer.BadParameter(f"must be >= 0, got {supernodes}", param_hint="'--supernodes'")
    if days < 1:
        raise typer.BadParameter(f"must be >= 1, got {days}", param_hint="'--days'")
    paths = certs.make_certificates(directory, host or [], valid_days=days)
    keys = certs.make_node_keys(directory / "keys", supernodes)
    lines = [
        f"CA certificate      {paths.ca_cert}  (copy to every SuperNode and CLI user)",
        f"CA key              {paths.ca_key}  (keep private; only for issuing certificates)",
        f"SuperLink cert/key  {paths.server_cert}, {paths.server_key}",
        *(f"SuperNode key pair  {k.private_key} (private), {k.public_key}" for k in keys),
    ]
    if keys:
        lines.append(
            "Register the public keys once the SuperLink runs: "
            f"umeda deploy register {directory / 'keys'}/*.pub --connection <name>"
        )
    typer.echo("\n".join(lines))


@deploy_app.command("register")
def deploy_register(
    public_keys: Annotated[list[Path], typer.Argument(help="SuperNode public keys (.pub).")],
    connection: Annotated[str, typer.Option(help="SuperLink connection in config.toml.")],
) -> None:
    """Register SuperNode public keys with a SuperLink that runs --enable-supernode-auth."""
    try:
        ids = certs.register_supernodes(public_keys, connection)
    except RuntimeError as err:
        typer.echo(f"Error: {err}", err=True)
        raise typer.Exit(code=1) from err
    typer.echo("\n".join(f"{key}: node id {i}" for key, i in zip(public_keys, ids, strict=True)))
