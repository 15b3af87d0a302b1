"""What the store commands and ``import-peft`` share: opening the store, and an adapter's bytes
checked, stored and reported as ``add-adapter`` does."""

from __future__ import annotations

from pathlib import Path

import typer

from adapters_store import Store
from policylib.cli.common import check_adapter_task, emit_json, fail

__all__ = ["open_store", "store_adapter"]


def open_store(store: Path | None, *, create: bool = False, read_only: bool = False) -> Store:
    """The store at ``store`` (default: :func:`adapters_store.layout.default_root`).

    :param create: create a missing store (the commands that add objects); otherwise a
        missing store is refused and nothing is created.
    :param read_only: open it without changing it (no temp sweep, no quarantine): the
        read-only commands and dry runs.
    :raises typer.Exit: no store there and not ``create`` (exit 2).
    """
    from adapters_store.layout import default_root

    root = Path(store).expanduser() if store is not None else default_root()
    if not create and not (root / "store.json").is_file():
        fail(
            f"no store at {root}: `policylib library seed --store {root}` copies the shipped library into it, "
            "add-base and add-adapter create it"
        )
    return Store(root, read_only=read_only)


def store_adapter(
    data: bytes,
    source: str,
    task: str,
    store: Path | None,
    base_bytes: bytes | None,
    document: bytes | None,
    *,
    dry_run: bool,
    json: bool,
    force: bool,
) -> None:
    """What ``add-adapter`` does with an adapter's bytes (``import-peft`` too): check its task and
    signature, store it and point ``task`` at it, and print the result.

    :raises adapters_store.StoreError: invalid or incompatible adapter (nothing is stored).
    :raises policylib.errors.UntrustedAdapterError: a signature that does not cover it.
    """
    from policylib.cli.trust import adapter_facts, check_covers

    check_adapter_task(data, source, task, force=force)
    if document is not None:
        check_covers(document, adapter_facts(data, source=source), task)
    st = open_store(store, create=True)
    res = st.add_adapter(data, task, dry_run=dry_run, base=base_bytes, source=source)
    if document is not None and not dry_run:
        st.add_signature(res.digest, document)
    if json:
        emit_json(res.to_json())
        return
    verb = "would point" if dry_run else "pointed"
    note = " (already stored)" if res.existed else ""
    typer.echo(f"{'valid adapter' if dry_run else 'stored adapter'} {res.digest}{note}")
    typer.echo(f"{verb} task {task} -> {res.digest.short} (was {res.previous or 'unset'})")
