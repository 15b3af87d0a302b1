"""``policylib add-adapter`` and ``policylib add-base``: validate a file and put it in the store.

Registered by :mod:`policylib.cli.app`. ``add-adapter`` refuses a task that is not a task of
the adapter's family ("did you mean ...") and an adapter whose metadata names another task;
``--force`` accepts both, with a warning. Both create a missing store. Errors and exit codes
are those of :mod:`policylib.cli.store`.
"""

from __future__ import annotations

from pathlib import Path

import typer

from policylib.cli.common import (
    FORCE_OPTION,
    JSON_OPTION,
    adapter_family,
    check_adapter_task,
    check_task,
    emit_json,
    read_input,
    user_errors,
)
from policylib.cli.store import STORE_HELP, open_store

__all__ = ["add_adapter_cmd", "add_base_cmd"]


def add_adapter_cmd(
    file: Path = typer.Argument(..., help="Adapter file (.safetensors) to validate and store.", show_default=False),
    task: str = typer.Option(
        ...,
        "--task",
        "-t",
        help="Task to point at the adapter: a Meta-World v3 task, or a task of the adapter's base's family "
        "(another name needs --force; any name follows the pattern ^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$, no '..').",
    ),
    store: Path | None = typer.Option(None, "--store", help=STORE_HELP, file_okay=False),
    dry_run: bool = typer.Option(False, "--dry-run", help="Validate only; write nothing."),
    json: bool = JSON_OPTION,
    base: Path | None = typer.Option(
        None,
        "--base",
        help="Base file, if the adapter's base is not yet in the store (it is validated and stored too).",
    ),
    signature: Path | None = typer.Option(
        None,
        "--signature",
        help="Detached signature (from `policylib sign`) to store with the adapter; it must cover this "
        "adapter, TASK and its base.",
    ),
    force: bool = FORCE_OPTION,
) -> None:
    """Validate an adapter, store it, and point TASK at it (atomically).

    Refuses a task that is not a task of the adapter's family (Meta-World v3 for an adapter of
    Meta-World's sizes, the task list of a ``--base`` that declares one) and an adapter whose
    metadata names another task (``--force`` accepts both, with a warning).
    """
    from adapters_store.names import validate_task_name
    from policylib.cli.trust import adapter_facts, check_covers, read_signature

    with user_errors(catch_all=True):
        _check_adapter_family(validate_task_name(task), file, base, force)
        data = read_input(file)
        check_adapter_task(data, str(file), task, force=force)
        base_bytes = read_input(base) if base is not None else None
        document = read_signature(signature) if signature is not None else None
        if document is not None:
            check_covers(document, adapter_facts(data, source=str(file)), task)
        st = open_store(store, create=True)
        res = st.add_adapter(data, task, dry_run=dry_run, base=base_bytes, source=str(file))
        if document is not None and not dry_run:
            st.add_signature(res.digest, document)
        if json:
            emit_json(res.to_json())
            return
        verb = "would point" if dry_run else "pointed"
        note = " (already stored)" if res.existed else ""
        typer.echo(f"{'valid adapter' if dry_run else 'stored adapter'} {res.digest}{note}")
        typer.echo(f"{verb} task {task} -> {res.digest.short} (was {res.previous or 'unset'})")


def add_base_cmd(
    file: Path = typer.Argument(..., help="Base policy file (.safetensors) to validate and store.", show_default=False),
    store: Path | None = typer.Option(None, "--store", help=STORE_HELP, file_okay=False),
    json: bool = JSON_OPTION,
) -> None:
    """Validate a base policy and store it."""
    with user_errors(catch_all=True):
        data = read_input(file)
        res = open_store(store, create=True).add_base(data, source=str(file))
        if json:
            emit_json(res.to_json())
            return
        typer.echo(f"stored base {res.digest}{' (already stored)' if res.existed else ''}")


def _check_adapter_family(task: str, file: Path, base: Path | None, force: bool) -> None:
    """Refuse ``task`` if it is not a task of the adapter's family (a Meta-World name needs no file read)."""
    from policylib.family import METAWORLD_V3

    family = METAWORLD_V3
    if not METAWORLD_V3.knows(task):
        try:
            from adapters_store import formats

            meta = formats.parse_object(read_input(base), source=str(base)).meta if base is not None else None
            family = adapter_family(read_input(file), str(file), meta)
        except Exception:  # an unreadable file: refused by name here, by its own error otherwise
            family = METAWORLD_V3
    check_task(task, force=force, forceable=True, family=family)
