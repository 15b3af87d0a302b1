"""The checks of an adapter before it is stored, signed or pushed: the task it names, the task
family it belongs to, and what a signature of it covers.

Each takes the adapter's :class:`~adapters_store.formats.ParsedObject`, read and parsed once by
the caller (its bytes, digest and metadata); nothing here reads, hashes or parses it again. A
check that ``--force`` may override returns the warning to give instead of raising.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from adapters_store import formats
from adapters_store.formats import ParsedObject
from policylib.errors import AdapterError
from policylib.family import TaskFamily, default_family, family_of
from policylib.trust import load_private_key, sign_adapter
from policylib.trust.statement import check_covers


def adapter_family(adapter: ParsedObject, base_meta: Mapping[str, Any] | None = None) -> TaskFamily:
    """The task family an adapter's task must belong to: its base's (``base_meta``), else
    Meta-World v3 for an adapter of Meta-World's sizes and any name otherwise (the robot checks the base).

    :param adapter: the parsed adapter file.
    :param base_meta: the metadata of its base, when known.
    """
    if base_meta is not None:
        return family_of(base_meta)
    mean, log_std = adapter.tensors.get("obs_rms.mean"), adapter.tensors.get("log_std")
    return default_family(mean.shape[0] if mean else 0, log_std.shape[0] if log_std else 0)


def check_adapter_task(adapter: ParsedObject, task: str, *, force: bool = False) -> str | None:
    """Refuse an adapter whose metadata names another task than ``task``.

    :param adapter: the parsed adapter file (its ``source`` names it in the message).
    :param task: the ``--task`` value.
    :param force: accept a mismatch.
    :raises AdapterError: the metadata names another task (a file that is not an adapter, or names
        no task, passes: the store or the robot refuses it with its own message).
    :return: the warning to give when ``force`` accepts a mismatch, else ``None``.
    """
    named = adapter.meta.get("task") if adapter.kind == formats.KIND_ADAPTER else None
    if not isinstance(named, str) or named == task:
        return None
    if not force:
        raise AdapterError(
            f"{adapter.source} is an adapter for {named}, not for --task {task} (--force uses it for {task} anyway)"
        )
    return f"{adapter.source} is an adapter for {named}; using it for {task} (--force)"


def signed_fields(adapter: ParsedObject) -> tuple[str, str]:
    """The task and base digest a signature of ``adapter`` names (with its digest).

    :raises AdapterError: a base rather than an adapter, or metadata without task or base.
    :return: ``(task, base_digest)`` of its metadata.
    """
    if adapter.kind != formats.KIND_ADAPTER:
        raise AdapterError(f"{adapter.source} is a {adapter.kind!r} file, not an adapter: only adapters are signed")
    task, base = adapter.meta.get("task"), adapter.meta.get("base_digest")
    if not isinstance(task, str) or not isinstance(base, str):
        raise AdapterError(f"{adapter.source} has no task or base_digest in its metadata")
    return task, base


def check_signature_covers(document: bytes, adapter: ParsedObject, task: str) -> None:
    """Refuse a signature that is not about this adapter, its base and ``task``
    (:func:`policylib.trust.check_covers`).

    :raises AdapterError: not an adapter, or metadata without task or base.
    :raises UntrustedAdapterError: malformed, or a statement about another adapter, task or base.
    """
    check_covers(document, adapter.digest, signed_fields(adapter)[1], task)


def sign_adapter_file(
    adapter: ParsedObject, key: Path, *, signer: str | None = None, task: str | None = None
) -> tuple[bytes, str]:
    """Sign an adapter with an Ed25519 private key: the one signing path of the command line
    (``sign``, ``push --sign-key``, ``finetune --sign-key``).

    :param adapter: the parsed adapter file.
    :param key: the signer's private key file (``NAME.key``).
    :param signer: the signer's name (default: the key file's stem).
    :param task: the task the signature is for (default: the task in the adapter's metadata;
        give the task name the adapter is published under when it differs).
    :raises ConfigError: the key cannot be loaded, or an invalid signer or task name.
    :raises AdapterError: not an adapter.
    :return: the signature document and the task it covers.
    """
    named, base = signed_fields(adapter)
    private_key = load_private_key(key)
    name = signer if signer is not None else Path(key).stem
    task = task if task is not None else named
    return sign_adapter(private_key, name, adapter.digest, task, base), task
