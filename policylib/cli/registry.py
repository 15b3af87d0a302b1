"""Registry commands: ``policylib registry serve`` (a store served read-only) and ``policylib publish``.

Registered by :mod:`policylib.cli.app`. ``publish`` is the registry's only write; in a deployment
of ``policylib secure init`` only the trainer's certificate may use it.
"""

from __future__ import annotations

from pathlib import Path

import typer

from adapters_store import Store
from policylib.cli.common import FORCE_OPTION, client_config, print_result
from policylib.cli.serve import INSECURE_HELP, LISTEN_HELP, checked_adapter
from policylib.cliopts import (
    CONNECT_OPTION,
    JSON_OPTION,
    LOG_FORMAT_OPTION,
    VERBOSE_OPTION,
    ZENOH_CONFIG_OPTION,
    ZENOH_MODE_OPTION,
    check_zenoh_options,
    setup_logging,
)
from policylib.exitcodes import run

registry_app = typer.Typer(
    no_args_is_help=True, help="The registry: a store served read-only to many robots over Zenoh."
)


@registry_app.command("serve")
def registry_serve_cmd(
    store: Path | None = typer.Option(None, help="Store directory to serve (default: $POLICYLIB_STORE or the user's)."),
    listen: list[str] | None = typer.Option(None, "--listen", "-l", help=LISTEN_HELP),
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    read_only: bool = typer.Option(False, "--read-only", help="Do not accept publishes (a mirror)."),
    insecure: bool = typer.Option(False, "--insecure", help=INSECURE_HELP),
    log_format: str | None = LOG_FORMAT_OPTION,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """Serve a store under policylib/registry/... (refs, objects in chunks, signatures) until SIGTERM/SIGINT.

    Two registries serving the same store are replicas: robots take whichever answers.
    """
    from policylib.serve import zconfig
    from policylib.serve.process import run_until_signal
    from policylib.serve.protection import check_protected
    from policylib.serve.registry import RegistryServer

    setup_logging(verbose, fmt=log_format)
    check_zenoh_options(mode, zenoh_config, mode_flag="--mode")
    conf = run(zconfig.server_config, listen or None, connect or None, mode, zenoh_config)
    run(check_protected, conf, insecure=insecure)
    server = RegistryServer(run(Store, store), conf, writable=not read_only)
    raise typer.Exit(run(run_until_signal, server))


def publish_cmd(
    file: Path = typer.Argument(..., help="Adapter file (safetensors) to publish."),
    task: str = typer.Option(..., "--task", "-t", help="Meta-World v3 task to publish it under."),
    sign_key: Path | None = typer.Option(
        None,
        "--sign-key",
        help="Sign the adapter for --task with this private key (NAME.key) and publish the signature.",
    ),
    signature: Path | None = typer.Option(None, "--signature", help="Publish this detached signature with it."),
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    timeout: float = typer.Option(60.0, help="Seconds to wait for the registry's acknowledgement."),
    force: bool = FORCE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Publish an adapter (and its signature) to the registry; print the stored digest.

    Robots started with ``serve --registry`` fetch it at their next select of the task.
    """
    from policylib.serve.registry import publish_adapter

    conf = client_config(connect, mode, zenoh_config, mode_flag="--mode")
    adapter, document = checked_adapter(file, task, force, sign_key, signature)
    reply = run(publish_adapter, adapter, task, conf, signature=document, timeout=timeout)
    print_result(json, reply.model_dump(), reply.adapter)
