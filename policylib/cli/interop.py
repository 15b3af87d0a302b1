"""Interop commands: ``policylib import-base``, ``policylib export`` (SB3 zip or PEFT directory) and
``policylib import-peft``.

SB3's loaders unpickle parts of their files: import only trusted files.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from policylib.files.artifacts import BaseArtifact

from adapters_store import formats
from adapters_store.names import validate_task_name
from policylib.cli.add import store_adapter
from policylib.cli.common import FORCE_OPTION, check_task, read_input, warn
from policylib.cli.store import STORE_OPTION, existing_store
from policylib.cli.trust import read_signature, signature_path
from policylib.cliopts import JSON_OPTION
from policylib.errors import UntrustedAdapterError
from policylib.exitcodes import fail, run, user_errors
from policylib.family import read_family
from policylib.library import read_listing


def import_base_cmd(
    model_zip: Path = typer.Argument(..., help="A TRUSTED SB3 PPO zip (SB3's loader unpickles parts of it)."),
    out: Path = typer.Option(..., help="Base file to write (.safetensors)."),
    vecnormalize: Path | None = typer.Option(None, help="The run's TRUSTED VecNormalize pickle (obs statistics)."),
    task: str | None = typer.Option(None, help="Task the model was trained on (metadata)."),
    family: Path | None = typer.Option(
        None,
        help='Task family file, JSON {"name": ..., "tasks": [...]}: the task names the base serves '
        "(default: Meta-World v3 for a 39-observation, 4-action policy; otherwise any task name).",
    ),
) -> None:
    """Turn a trusted SB3 PPO zip into a policylib base (safetensors + JSON metadata).

    The base records the policy's observation and action spaces, its network, the
    ``--vecnormalize`` statistics and its task family.
    """
    from policylib.files.sb3 import import_sb3

    extra: dict[str, Any] = {"task": task} if task else {}
    if family is not None:
        extra["family"] = run(read_family, family).to_meta()
    digest = run(import_sb3, model_zip, out, vecnormalize, extra or None)
    typer.echo(digest)


def export_cmd(
    base: Path = typer.Option(..., help="Base (or full fine-tune) file."),
    adapter: Path | None = typer.Option(None, help="Adapter to merge into the base (with --peft: to export)."),
    out: Path = typer.Option(
        ..., help="SB3 zip to write (the VecNormalize pickle goes beside it); with --peft, a directory."
    ),
    peft: bool = typer.Option(
        False,
        "--peft",
        help="Write the adapter as a PEFT LoRA directory (adapter_config.json, adapter_model.safetensors, "
        "a model card) for `PeftModel.from_pretrained` on the policy of `export --base`.",
    ),
) -> None:
    """Write a merged plain SB3 PPO zip that `PPO.load` runs (+ <stem>.vecnormalize.pkl), or with
    --peft the adapter in the PEFT layout."""
    if peft:
        with user_errors(catch_all=True):
            if adapter is None:
                fail("--peft exports an adapter: give --adapter")
            typer.echo(export_peft_dir(base, adapter, out))
        return
    from policylib.files.artifacts import load_adapter, load_base
    from policylib.files.sb3 import export_sb3
    from policylib.train.hyperparams import load_hyperparams

    b = run(load_base, base)
    a = run(load_adapter, adapter, b) if adapter else None
    hp = run(load_hyperparams, a.task if a is not None else b.meta.get("task", "default"))
    zip_path, vn_path = run(export_sb3, b, out, a, ppo_kwargs=hp.ppo_kwargs())
    typer.echo(f"{zip_path}\n{vn_path}")


def _signature_of(adapter: Path, digest: str) -> bytes | None:
    """The adapter's signature: the ``.sig`` beside its file, else one the default store holds."""

    sig = signature_path(adapter)
    if sig.is_file():
        return read_signature(sig)
    st = existing_store(None)
    docs = st.signatures(digest) if st is not None else []
    return docs[0] if docs else None


def _heldout(digest: str) -> dict | None:
    """The held-out evaluation the shipped library records for this adapter, if it is one of its adapters."""

    for entry in read_listing().get("tasks", {}).values():
        if entry.get("adapter") == digest:
            return entry.get("heldout")
    return None


def export_peft_dir(base: Path, adapter: Path, out: Path) -> Path:
    """``export --peft``: check the adapter against its base, then write the PEFT directory with its card."""
    from policylib.files.artifacts import load_adapter, load_base
    from policylib.files.peft import export_peft, model_card
    from policylib.trust.statement import describe_signature

    b = load_base(base)
    raw = read_input(adapter)
    a = load_adapter(raw, b)
    signature = _signature_of(adapter, a.digest)
    signers = [describe_signature(signature)] if signature is not None else []
    card = model_card(a, _heldout(a.digest), [s for s in signers if "error" not in s], b.digest)
    return export_peft(a, raw, out, card, signature)


def import_peft_cmd(
    directory: Path = typer.Argument(
        ..., help="A PEFT LoRA directory (from `export --peft`, or PEFT's save_pretrained)."
    ),
    task: str | None = typer.Option(
        None, "--task", "-t", help="Task to point at the adapter (default: the exported adapter's task)."
    ),
    store: Path | None = STORE_OPTION,
    base: Path | None = typer.Option(
        None, "--base", help="Base file, if the adapter's base is not yet in the store (validated and stored too)."
    ),
    signature: Path | None = typer.Option(
        None,
        "--signature",
        help="Detached signature to store with it (default: the directory's adapter.sig, if it covers it).",
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Validate only; write nothing."),
    json: bool = JSON_OPTION,
    force: bool = FORCE_OPTION,
) -> None:
    """Store a PEFT LoRA adapter: rebuilt as a policylib adapter, then checked and stored as `add-adapter` does."""
    from policylib.files.checks import check_signature_covers
    from policylib.files.peft import SIGNATURE, read_peft

    with user_errors(catch_all=True):
        if task is not None:
            check_task(validate_task_name(task), force=force, forceable=True)
        base_bytes = read_input(base) if base is not None else None
        b = _base_for(base_bytes, store)
        adapter = formats.parse_object(read_peft(directory, b, task), source=str(directory))
        task = task or adapter.meta["task"]
        check_task(validate_task_name(task), force=force, forceable=True)
        document = read_signature(signature) if signature is not None else None
        own = Path(directory) / SIGNATURE
        if document is None and own.is_file():
            document = read_signature(own)
            try:
                check_signature_covers(document, adapter, task)
            except UntrustedAdapterError as e:
                warn(f"{own} is not stored: {e} (the adapter changed since it was signed; sign it again)")
                document = None
        store_adapter(adapter, task, store, base_bytes, document, dry_run=dry_run, json=json, force=force)


def _base_for(base_bytes: bytes | None, store: Path | None) -> BaseArtifact | None:
    """The base to take log_std and statistics from when a PEFT directory has no extras: --base, else the store's only base."""
    from policylib.files.artifacts import load_base

    if base_bytes is not None:
        return load_base(base_bytes)
    st = existing_store(store)
    bases = st.list_objects("base") if st is not None else []
    return load_base(st.get(bases[0])) if len(bases) == 1 else None
