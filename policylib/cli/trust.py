"""Provenance and deployment-security commands: ``policylib keys generate``, ``policylib sign``
and ``policylib secure init``.

Registered by :mod:`policylib.cli.app`. ``keys generate`` writes an Ed25519 key pair
(:func:`policylib.trust.generate_key`); ``sign`` writes a detached signature over an
adapter file's digest, task and base digest (:func:`policylib.trust.sign_adapter`), which
``add-adapter --signature``, ``push --signature`` and ``serve --trust`` use; ``secure init``
writes a CA, role certificates and one Zenoh config per role
(:func:`policylib.serve.secure.init_secure`). :func:`policylib.files.checks.sign_adapter_file`
is the one signing path of the command line (``sign``, ``push --sign-key``, ``finetune --sign-key``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from policylib.cli.common import fail, run, user_errors
from policylib.cliopts import LOG_DENIALS_OPTION

__all__ = [
    "keys_app",
    "read_signature",
    "secure_app",
    "sign_cmd",
    "signature_path",
    "signer_line",
    "write_signature",
]

keys_app = typer.Typer(
    name="keys",
    help="Ed25519 signing keys for adapter signatures.",
    no_args_is_help=True,
    add_completion=False,
)
secure_app = typer.Typer(
    name="secure",
    help="Mutual TLS and access control for a deployment (certificates and Zenoh configs).",
    no_args_is_help=True,
    add_completion=False,
)

#: Suffix of a detached signature file (``adapter.actor.safetensors`` -> ``adapter.actor.sig``).
SIGNATURE_SUFFIX = ".sig"
_ROLES_HELP = "Comma-separated roles to issue certificates for (controller, supervisor, trainer, operator)."


def signature_path(adapter: Path) -> Path:
    """Where the detached signature of an adapter file goes: the file with its last suffix replaced by ``.sig``."""
    adapter = Path(adapter)
    return adapter.with_suffix(SIGNATURE_SUFFIX) if adapter.suffix else adapter.with_name(adapter.name + ".sig")


def read_signature(path: Path) -> bytes:
    """Read a detached signature file and check its form (not the signature itself).

    :param path: the ``.sig`` file.
    :raises adapters_store.BadInputFile: missing, unreadable, not a regular file or too large.
    :raises UntrustedAdapterError: not a well-formed signature document.
    :return: its bytes.
    """
    from adapters_store.readers import read_input_file
    from policylib.trust import parse_signature
    from policylib.trust.statement import MAX_SIGNATURE_BYTES

    document = read_input_file(path, MAX_SIGNATURE_BYTES)
    parse_signature(document)
    return document


def signer_line(sig: dict[str, Any]) -> str:
    if "error" in sig:
        return f"unreadable signature ({sig['error']})"
    if sig.get("verified"):
        how = f"verified: trusted key {sig['verified']}"
    elif "refused" in sig:
        how = f"NOT trusted: {sig['refused']}"
    else:
        how = "declared, not verified (--trust verifies)"
    return f"{sig['signer']} ({sig['key_id']}, task {sig['task']}, {sig['time']}; {how})"


def write_signature(path: Path, document: bytes) -> None:
    """Write a signature document atomically (replacing an older one)."""
    from adapters_store.fsio import atomic_write_bytes

    atomic_write_bytes(path, document)


# ---------------------------------------------------------------------------- commands


@keys_app.command("generate")
def keys_generate_cmd(
    name: str = typer.Argument(..., help="The signer's name (also the key files' stem), e.g. alice."),
    out: Path = typer.Option(Path("."), "--out", help="Directory to write NAME.key and NAME.pub into."),
) -> None:
    """Generate an Ed25519 key pair: NAME.key (private, mode 0600) and NAME.pub (hand it to whoever trusts NAME).

    Refuses to overwrite an existing key file (exit 2).
    """
    from policylib.trust import generate_key, key_id, load_public_key

    private_path, public_path = run(generate_key, name, out)
    typer.echo(f"private key: {private_path}  (keep it secret)")
    typer.echo(f"public key:  {public_path}  ({key_id(load_public_key(public_path))})")


def sign_cmd(
    adapter: Path = typer.Argument(..., help="Adapter file (.safetensors) to sign.", show_default=False),
    key: Path = typer.Option(..., "--key", help="The signer's private key file (NAME.key)."),
    signer: str | None = typer.Option(None, "--signer", help="The signer's name (default: the key file's stem)."),
    task: str | None = typer.Option(
        None, "--task", help="Task the adapter is published under (default: the task in its metadata)."
    ),
    out: Path | None = typer.Option(None, "--out", help="Signature file (default: ADAPTER with suffix .sig)."),
) -> None:
    """Write a detached signature over an adapter's digest, task, base digest, signer and time."""
    from adapters_store import formats
    from adapters_store.readers import read_input_file
    from policylib.files.checks import sign_adapter_file

    with user_errors():
        parsed = formats.parse_object(read_input_file(adapter), source=str(adapter))
        document, signed_task = sign_adapter_file(parsed, key, signer=signer, task=task)
        dest = out if out is not None else signature_path(adapter)
        write_signature(dest, document)
    typer.echo(f"signed {parsed.digest} (task {signed_task}, base {parsed.meta['base_digest'][:19]}) -> {dest}")


@secure_app.command("init")
def secure_init_cmd(
    directory: Path = typer.Argument(..., metavar="DIR", help="Directory to write into (no file is overwritten)."),
    robot: list[str] = typer.Option(
        ...,
        "--robot",
        "-r",
        help="Robot id (the key expressions policylib/<robot>/...). Repeat it for a fleet: one CA, a router "
        "holding a per-robot ACL, certificates for each robot's server and controller, the supervisor, the "
        "trainer, the operator and the registry.",
    ),
    router: str | None = typer.Option(
        None, "--router", help="Make a fleet (also of one robot) whose router is reached at this host."
    ),
    roles: str = typer.Option("controller,supervisor,trainer,operator", "--roles", help=_ROLES_HELP),
    host: list[str] | None = typer.Option(
        None,
        "--host",
        help="Host name or IP address clients reach the server by (repeatable; the first is the listen and "
        "connect host). Default: 127.0.0.1 and localhost.",
    ),
    port: int = typer.Option(7447, "--port", help="The server's TLS port."),
) -> None:
    """Create a CA, the server's and each role's certificate, and one Zenoh config per role (mTLS + ACL).

    Start the server with ``policylib serve --zenoh-config DIR/server.json5`` and give every
    other program its role's config (``--zenoh-config DIR/<role>.json5``). Keep ``ca.key``
    offline: it issues certificates.
    """
    from policylib.serve.secure import DEFAULT_HOSTS, init_secure

    if len(robot) > 1 or router is not None:
        _init_fleet(directory, robot, router, host, port)
        return
    chosen = [r.strip() for r in roles.split(",") if r.strip()]
    if not chosen:
        fail("--roles names no role")
    layout = run(init_secure, directory, robot[0], chosen, tuple(host or DEFAULT_HOSTS), port=port)
    typer.echo(f"CA:      {layout.ca_cert} (its key {layout.ca_key}: keep it offline)")
    for name, config in layout.configs.items():
        typer.echo(f"{name + ':':<12} --zenoh-config {config}  (certificate CN {layout.common_names[name]})")
    typer.echo(f"the server listens on {', '.join(layout.listen)}; roles connect to {', '.join(layout.connect)}")


def _print_fleet(layout) -> None:
    for name, config in layout.configs.items():
        typer.echo(f"{name + ':':<22} --zenoh-config {config}")


def _init_fleet(directory: Path, robots: list[str], router: str | None, host: list[str] | None, port: int) -> None:
    """``secure init --robot r1 --robot r2 ... [--router HOST]``: one CA for the fleet."""
    from policylib.serve.secure import DEFAULT_HOSTS
    from policylib.serve.secure_fleet import init_fleet

    hosts = tuple(dict.fromkeys([*([router] if router else []), *(host or DEFAULT_HOSTS)]))
    layout = run(init_fleet, directory, robots, hosts, port=port)
    typer.echo(f"CA:      {directory / 'ca.pem'} (its key {directory / 'ca.key'}: keep it offline)")
    _print_fleet(layout)
    typer.echo(
        f"run the router with `policylib secure router {directory}` (it listens on {', '.join(layout.listen)}); "
        "every other program connects to it with its own config"
    )


@secure_app.command("add-robot")
def secure_add_robot_cmd(
    directory: Path = typer.Argument(
        ..., metavar="DIR", help="A fleet directory of `secure init --robot ... --robot ...`."
    ),
    robot: str = typer.Option(..., "--robot", "-r", help="The new robot's id."),
) -> None:
    """Issue a new robot's server and controller certificates with the fleet's CA; extend the router's ACL.

    No other certificate is re-issued. Restart the router to apply its new ACL.
    """
    from policylib.serve.secure_fleet import add_robot

    layout = run(add_robot, directory, robot)
    _print_fleet(layout)
    typer.echo(f"the fleet now has {len(layout.robots)} robots; restart the router to apply its ACL")


@secure_app.command("router")
def secure_router_cmd(
    directory: Path = typer.Argument(
        ..., metavar="DIR", help="A fleet directory (its router.json5), or a config file."
    ),
    log_denials: bool = LOG_DENIALS_OPTION,
) -> None:
    """Run the fleet's Zenoh router (mTLS and the per-robot ACL) until SIGTERM/SIGINT."""
    from policylib.cli.common import denial_log, setup_logging
    from policylib.serve.secure_fleet import run_router

    setup_logging(False)
    config = directory / "router.json5" if directory.is_dir() else directory
    with denial_log(log_denials):
        code = run(run_router, config)
    raise typer.Exit(code)
