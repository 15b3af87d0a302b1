"""``policylib add-adapter`` and ``policylib add-base``: validate a file and put it in the store.

Registered by :mod:`policylib.cli.app`. ``add-adapter`` refuses a task that is not a task of
the adapter's family ("did you mean ...") and an adapter whose metadata names another task;
``--force`` accepts both, with a warning. Both create a missing store. Errors and exit codes
are those of :mod:`policylib.cli.store`.
"""

from __future__ import annotations

from pathlib import Path

import typer

from adapters_store import formats
from adapters_store.names import validate_task_name
from policylib.cli.common import FORCE_OPTION, check_task, emit_json, print_result, read_input, read_parsed, warn
from policylib.cli.store import STORE_OPTION, existing_store, open_store
from policylib.cli.trust import read_signature
from policylib.cliopts import JSON_OPTION
from policylib.exitcodes import user_errors
from policylib.family import METAWORLD_V3


def add_adapter_cmd(
    file: Path = typer.Argument(..., help="Adapter file (.safetensors) to validate and store.", show_default=False),
    task: str = typer.Option(
        ...,
        "--task",
        "-t",
        help="Task to point at the adapter: a Meta-World v3 task, or a task of the adapter's base's family "
        "(another name needs --force; any name follows the pattern ^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$, no '..').",
    ),
    store: Path | None = STORE_OPTION,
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

    with user_errors(catch_all=True):
        adapter = _check_adapter_family(validate_task_name(task), file, base, force, store) or read_parsed(file)
        base_bytes = read_input(base) if base is not None else None
        document = read_signature(signature) if signature is not None else None
        store_adapter(adapter, task, store, base_bytes, document, dry_run=dry_run, json=json, force=force)


def add_base_cmd(
    file: Path = typer.Argument(..., help="Base policy file (.safetensors) to validate and store.", show_default=False),
    store: Path | None = STORE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Validate a base policy and store it."""
    with user_errors(catch_all=True):
        data = read_input(file)
        res = open_store(store, create=True).add_base(data, source=str(file))
        print_result(json, res.to_json(), f"stored base {res.digest}{' (already stored)' if res.existed else ''}")


def _stored_base_meta(adapter: formats.ParsedObject, store: Path | None) -> dict | None:
    """The metadata of the adapter's base if ``store`` holds it (``None`` otherwise)."""

    digest = adapter.meta.get("base_digest")
    st = existing_store(store) if isinstance(digest, str) else None
    return formats.parse_object(st.get(digest)).meta if st is not None and st.has(digest) else None


def _check_adapter_family(task: str, file: Path, base: Path | None, force: bool, store: Path | None):
    """Refuse ``task`` if it is not a task of the adapter's family (a Meta-World name needs no file read).

    :return: the parsed adapter file when it was read for its family (``None`` otherwise).
    """
    from policylib.files.checks import adapter_family

    family, parsed = METAWORLD_V3, None
    if not METAWORLD_V3.knows(task):
        try:
            parsed = read_parsed(file)
            meta = read_parsed(base).meta if base is not None else None
            family = adapter_family(parsed, meta if meta is not None else _stored_base_meta(parsed, store))
        except Exception:  # an unreadable file: refused by name here, by its own error otherwise
            family = METAWORLD_V3
    check_task(task, force=force, forceable=True, family=family)
    return parsed


def store_adapter(
    adapter: formats.ParsedObject,
    task: str,
    store: Path | None,
    base_bytes: bytes | None,
    document: bytes | None,
    *,
    dry_run: bool,
    json: bool,
    force: bool,
) -> None:
    """What ``add-adapter`` does with an adapter file, read and parsed once (``import-peft`` too):
    check its task and signature, store it and point ``task`` at it, and print the result.

    :raises adapters_store.StoreError: invalid or incompatible adapter (nothing is stored).
    :raises policylib.errors.UntrustedAdapterError: a signature that does not cover it.
    """
    from policylib.files.checks import check_adapter_task, check_signature_covers

    warn(check_adapter_task(adapter, task, force=force))
    if document is not None:
        check_signature_covers(document, adapter, task)
    st = open_store(store, create=True)
    res = st.add_adapter(adapter, task, dry_run=dry_run, base=base_bytes)
    if document is not None and not dry_run:
        st.add_signature(res.adapter, document)
    if json:
        emit_json(res.to_json())
        return
    verb = "would point" if dry_run else "pointed"
    note = " (already stored)" if res.existed else ""
    typer.echo(f"{'valid adapter' if dry_run else 'stored adapter'} {res.digest}{note}")
    typer.echo(f"{verb} task {task} -> {res.digest.short} (was {res.previous or 'unset'})")
