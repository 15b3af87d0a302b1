"""Store commands: ``policylib add-base``, ``add-adapter`` and the ``adapters`` group
(list, show, export, history, rollback, rm, verify, gc).

Registered by :mod:`policylib.cli.app`. Every listing command takes ``--json``. ``add-base``
and ``add-adapter`` create a missing store; every other command refuses it (nothing is
created). A digest may be given as ``sha256:<hex>`` or as bare hex digits, in full or as an
unambiguous prefix of at least 4 digits. ``add-adapter`` refuses a task that is not a
Meta-World v3 task ("did you mean ...") and an adapter whose metadata names another task;
``--force`` accepts both, with a warning. On error a command prints one line ``error: ...``
on stderr and exits with the codes of :mod:`policylib.exitcodes`: 2 for bad input (invalid
name, invalid or incompatible object, unknown task or digest, a missing store or input
file), 1 for other store errors (corruption, lock timeout, I/O) and for a verification that
finds problems.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json as _json
import logging
from pathlib import Path
from typing import Any

import typer

from adapters_store import DEFAULT_GRACE_SECONDS, Store, StoreError
from adapters_store.fsio import atomic_write_bytes
from adapters_store.layout import default_root
from adapters_store.names import DIGEST_PREFIX, digest_prefix
from policylib.cli.common import emit_json, print_result, print_table
from policylib.cli.trust import signer_line
from policylib.cliopts import JSON_OPTION
from policylib.exitcodes import EXIT_FAILURE, fail, user_errors
from policylib.library.marks import BELOW_BAR, adapter_mark_json

log = logging.getLogger(__name__)

adapters_app = typer.Typer(
    no_args_is_help=True, help="Inspect and manage the adapter store (tasks, history, rollback, verify, gc)."
)

STORE_HELP = "Store directory (default: $POLICYLIB_STORE, else the user data dir's policylib/store)."
#: ``--store DIR``.
STORE_OPTION: Any = typer.Option(None, "--store", help=STORE_HELP, file_okay=False)
_TARGET_HELP = (
    "Task name, or digest: sha256:<64 hex> or the hex digits alone, or an unambiguous prefix of 4+ hex digits."
)


def _root(store: Path | None) -> Path:

    return Path(store).expanduser() if store is not None else default_root()


def open_store(store: Path | None, *, create: bool = False, read_only: bool = False) -> Store:
    """The store at ``store`` (default: :func:`adapters_store.layout.default_root`).

    :param create: create a missing store (the commands that add objects); otherwise a
        missing store is refused and nothing is created.
    :param read_only: open it without changing it (no temp sweep, no quarantine): the
        read-only commands and dry runs.
    :raises typer.Exit: no store there and not ``create`` (exit 2).
    """
    root = _root(store)
    if not create and not (root / "store.json").is_file():
        fail(
            f"no store at {root}: `policylib library seed --store {root}` copies the shipped library into it, "
            "add-base and add-adapter create it"
        )
    return Store(root, read_only=read_only)


def existing_store(store: Path | None) -> Store | None:
    """The store at ``store`` (default: the user's), opened read-only, or ``None`` if there is none."""
    root = _root(store)
    return Store(root, read_only=True) if (root / "store.json").is_file() else None


def _target(st: Store, target: str) -> str:
    """A task name as given, bare hex digits (not a task of ``st``) as a ``sha256:`` digest or prefix."""

    t = target.strip()
    h = digest_prefix(t)
    if h is None or (not t.lower().startswith(DIGEST_PREFIX) and st.ref(t) is not None):
        return t
    return DIGEST_PREFIX + h


def _when(t: Any) -> str:
    try:
        return _dt.datetime.fromtimestamp(float(t)).isoformat(timespec="seconds")
    except (TypeError, ValueError, OverflowError, OSError):
        return "?"


@adapters_app.command("list")
def list_cmd(
    store: Path | None = STORE_OPTION,
    all_objects: bool = typer.Option(False, "--all", "-a", help="List every object, not only task refs."),
    json: bool = JSON_OPTION,
) -> None:
    """List tasks and the objects they point at (or every object with --all)."""
    with user_errors(catch_all=True):
        st = open_store(store, read_only=True)
        refs = st.refs()
        if all_objects:
            items = [_object(st, d, [t for t, r in refs.items() if r == d]) for d in st.objects()]
            header = ["DIGEST", "KIND", "SIZE", "TASKS"]
            cells = [[i["digest"], i["kind"], str(i["size"]), ",".join(i["tasks"]) or "-"] for i in items]
        else:
            items = [{"task": t, **_object(st, d)} for t, d in refs.items()]
            header, cells = ["TASK", "KIND", "DIGEST"], [[i["task"], i["kind"], i["digest"]] for i in items]
        if json:
            emit_json(items)
            return
        if not items:
            typer.echo(f"no {'objects' if all_objects else 'tasks'} in {st.root}")
        print_table(header, cells)


def _object(st: Store, digest: str, tasks: list[str] | None = None) -> dict[str, Any]:
    """``list``'s facts of an object: digest, kind and size, and with ``tasks`` (``--all``) its base and tasks.

    An object that cannot be read is ``corrupt`` (``MISSING/CORRUPT`` as a task's).
    """
    try:
        inf = st.info(digest)
        kind, size, base = inf.kind, inf.size, inf.base_digest
    except StoreError as e:
        kind, size, base = "corrupt" if tasks is not None else "MISSING/CORRUPT", 0, None
        log.debug("cannot read %s: %s", digest, e)
    facts = {"digest": digest, "kind": kind, "size": size}
    return facts if tasks is None else {**facts, "base_digest": base, "tasks": tasks}


@adapters_app.command("show")
def show_cmd(
    target: str = typer.Argument(..., metavar="TASK-or-DIGEST", help=_TARGET_HELP),
    store: Path | None = STORE_OPTION,
    trust: list[Path] | None = typer.Option(
        None, "--trust", help="Verify the signatures against these public keys (NAME.pub files or directories)."
    ),
    json: bool = JSON_OPTION,
) -> None:
    """Show one object: kind, size, metadata, tensors, base and tasks (verified read).

    A signature's signer is what its statement declares unless ``--trust`` verifies it:
    then a verified one is named by its trusted key (the key file's name).
    """
    from policylib.trust import TrustSet
    from policylib.trust.trustset import stored_signatures

    with user_errors(catch_all=True):
        trust_set = TrustSet.from_paths(trust) if trust else None
        st = open_store(store, read_only=True)
        inf = st.info(_target(st, target))
        tasks = st.tasks_for(inf.digest)
        signatures = (
            stored_signatures(st.signatures(inf.digest), inf.digest, trust_set, inf.base_digest)
            if inf.kind == "adapter"
            else []
        )
        mark = _library_mark(str(inf.digest)) if inf.kind == "adapter" else None
        if json:
            emit_json({**inf.to_json(), "tasks": tasks, "signatures": signatures, "library_mark": mark})
            return
        typer.echo(f"digest:  {inf.digest}")
        typer.echo(f"kind:    {inf.kind}")
        typer.echo(f"size:    {inf.size} bytes")
        typer.echo(f"stored:  {_when(inf.mtime)}")
        if inf.base_digest:
            typer.echo(f"base:    {inf.base_digest}")
        typer.echo(f"tasks:   {', '.join(tasks) or '-'}")
        if inf.kind == "adapter":
            typer.echo(f"signers: {', '.join(map(signer_line, signatures)) or '- (unsigned)'}")
            typer.echo(f"library: {mark['text'] if mark else '- (not an adapter of the shipped library)'}")
        typer.echo("meta:")
        for line in _json.dumps(inf.meta, indent=2, sort_keys=True).splitlines():
            typer.echo(f"  {line}")
        typer.echo(f"tensors: {len(inf.tensors)}")
        for name, shape in sorted(inf.tensors.items()):
            typer.echo(f"  {name} {list(shape)}")


def _library_mark(digest: str) -> dict[str, Any] | None:
    """The shipped library's mark of an adapter; a warning on stderr names the figure of one below the bar."""

    mark = adapter_mark_json(digest)
    if mark is not None and mark["verdict"] == BELOW_BAR:
        typer.echo(f"warning: the shipped library's {mark['text']}; selecting it still works", err=True)
    return mark


@adapters_app.command("export")
def export_cmd(
    target: str | None = typer.Argument(None, metavar="[TASK-or-DIGEST]", help=_TARGET_HELP, show_default=False),
    out: Path = typer.Option(..., "--out", "-o", help="File to write (replaced atomically if it exists)."),
    base: bool = typer.Option(False, "--base", help="Export the store's base (the only one; else give its digest)."),
    store: Path | None = STORE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Write one object of the store (an adapter, or the base with --base) to a file, verified.

    The bytes are those ``add-adapter``/``add-base`` stored, checked against their digest on
    the way out: ``add-adapter``, ``push`` and ``eval`` take the file as it is.
    """

    with user_errors(catch_all=True):
        st = open_store(store, read_only=True)
        if not out.parent.is_dir() or out.is_dir():
            fail(f"--out {out}: {'is a directory' if out.is_dir() else f'no such directory {out.parent}'}")
        digest = _export_digest(st, target, base)
        data = st.get(digest)  # verified size + sha256
        atomic_write_bytes(out, data, mode=0o644)
        inf = st.info(digest)
        facts = {"digest": str(digest), "kind": inf.kind, "size": len(data), "out": str(out)}
        print_result(json, facts, f"wrote {inf.kind} {digest} ({len(data)} bytes) to {out}")


def _export_digest(st: Store, target: str | None, base: bool) -> str:
    """The digest ``export`` writes: the target's, or the store's only base with ``--base``."""
    if target is not None:
        digest = st.resolve(_target(st, target))
        if base and st.info(digest).kind != "base":
            fail(f"--base: {target} is not a base")
        return digest
    if not base:
        fail("give a task or digest to export, or --base for the store's base")
    bases = st.list_objects(kind="base")
    if len(bases) != 1:
        found = ", ".join(map(str, bases)) or "none"
        fail(f"--base: the store at {st.root} holds {len(bases)} bases ({found}); give the digest to export")
    return bases[0]


@adapters_app.command("history")
def history_cmd(
    task: str = typer.Argument(..., help="Task name."),
    store: Path | None = STORE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Show the history of a task's ref, oldest first."""
    with user_errors(catch_all=True):
        st = open_store(store, read_only=True)
        entries = st.history(task)
        current = st.ref(task)
        if json:
            emit_json({"task": task, "current": current, "entries": entries})
            return
        typer.echo(f"task {task}: current {current or 'unset'}")
        print_table(
            ["TIME", "ACTION", "DIGEST", "PREVIOUS"],
            [
                [
                    _when(e.get("time")),
                    str(e.get("action")) + (f" ({e['mode']})" if e.get("mode") else ""),
                    str(e.get("digest") or "-"),
                    str(e.get("previous") or "-"),
                ]
                for e in entries
            ],
        )


@adapters_app.command("rollback")
def rollback_cmd(
    task: str = typer.Argument(..., help="Task name."),
    to: str | None = typer.Option(
        None,
        "--to",
        metavar="DIGEST",
        help="Digest (or unique prefix) from the task's history; default: undo the last change.",
    ),
    store: Path | None = STORE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Point TASK back at an earlier version."""
    with user_errors(catch_all=True):
        st = open_store(store)
        before = st.ref(task)
        d = st.rollback(task, to if to is None else _target(st, to))
        print_result(
            json, {"task": task, "digest": d, "previous": before}, f"task {task} -> {d} (was {before or 'unset'})"
        )


@adapters_app.command("rm")
def rm_cmd(
    task: str = typer.Argument(..., help="Task name whose ref to remove (objects are kept until gc)."),
    store: Path | None = STORE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Remove a task's ref (history is kept, so `rollback` can restore it)."""
    with user_errors(catch_all=True):
        prev = open_store(store).remove_ref(task)
        print_result(json, {"task": task, "removed": prev}, f"removed task {task} (was {prev})")


@adapters_app.command("verify")
def verify_cmd(
    store: Path | None = STORE_OPTION,
    quarantine: bool = typer.Option(False, "--quarantine", help="Move corrupt objects to quarantine/."),
    repair: bool = typer.Option(
        False, "--repair", help="First drop history lines whose change never took effect (as each ref's state says)."
    ),
    json: bool = JSON_OPTION,
) -> None:
    """Check every object, ref and history file; exit 1 if any problem is found.

    Without ``--quarantine`` or ``--repair`` the store is not changed. Unconfirmed history
    lines (a writer killed between a history line and its ref update) are warnings: the
    exit code stays 0, and ``--repair`` settles them.
    """
    with user_errors(catch_all=True):
        st = open_store(store, read_only=not (quarantine or repair))
        settled = st.repair_history() if repair else {}
        rep = st.verify_report(quarantine=quarantine)
        if json:
            emit_json({**rep.to_json(), "repaired": settled})
        else:
            for task, n in settled.items():
                typer.echo(f"repaired: dropped {n} unconfirmed history line(s) of task {task}")
            for p in rep.problems:
                typer.echo(str(p))
            for p in rep.warnings:
                typer.echo(f"warning: {p}")
            mb = rep.bytes / 1e6
            typer.echo(
                f"{'ok' if rep.ok else 'FAILED'}: {rep.objects} objects ({mb:.1f} MB), {rep.refs} refs, "
                f"{len(rep.problems)} problem(s), {len(rep.warnings)} warning(s)"
            )
        if not rep.ok:
            fail(f"store verification found {len(rep.problems)} problem(s)", EXIT_FAILURE)


@adapters_app.command("gc")
def gc_cmd(
    grace: float = typer.Option(
        DEFAULT_GRACE_SECONDS, "--grace", metavar="SECONDS", min=0, help="Keep unreferenced objects younger than this."
    ),
    prune_history: bool = typer.Option(
        False, "--prune-history", help="Do not count objects named only in task histories as referenced."
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Report what would be removed; remove nothing."),
    store: Path | None = STORE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Remove unreferenced objects older than the grace period."""
    with user_errors(catch_all=True):
        st = open_store(store, read_only=dry_run)
        rep = st.gc(grace, prune_history=prune_history, dry_run=dry_run)
        rep = dataclasses.replace(rep, swept_temp=rep.swept_temp + st.swept_on_open)  # the open's sweep counts too
        if json:
            emit_json(rep.to_json())
            return
        for d in rep.removed:
            typer.echo(f"{'would remove' if dry_run else 'removed'} {d}")
        if rep.skipped_reason:
            typer.echo(f"nothing removed: {rep.skipped_reason}")
        typer.echo(
            f"{len(rep.removed)} object(s) {'to remove' if dry_run else 'removed'} "
            f"({rep.freed_bytes / 1e6:.1f} MB), {rep.kept} kept, {rep.swept_temp} temp file(s) swept"
        )
