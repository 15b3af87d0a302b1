"""What ``policylib adapters show`` says about an adapter beyond its file: its signatures and the
shipped library's mark (:mod:`policylib.library.marks`)."""

from __future__ import annotations

from typing import Any

import typer

from adapters_store import Store

__all__ = ["library_mark", "signatures_of", "signer_line"]


def signatures_of(st: Store, digest: str, trust: Any = None, base: str | None = None) -> list[dict[str, Any]]:
    """The statements of an adapter's stored signatures. Without ``trust`` they are what each
    statement declares (``verified`` is ``None``); with a :class:`~policylib.trust.TrustSet`
    each is verified for the adapter and ``base``: ``verified`` is the trusted key's name (the
    trust set's, not the statement's), or ``refused`` says why."""
    from policylib.cli.trust import describe_signature
    from policylib.errors import UntrustedAdapterError

    out = []
    for doc in st.signatures(digest):
        sig: dict[str, Any] = {**describe_signature(doc), "verified": None}
        if trust is not None and "error" not in sig:
            try:
                signed = trust.verify(doc, adapter_digest=digest, task=None, base_digest=base or "")
                sig["verified"] = trust.name_of(signed.statement.key_id)
            except UntrustedAdapterError as e:
                sig["refused"] = str(e)
        out.append(sig)
    return out


def signer_line(sig: dict[str, Any]) -> str:
    """One signature as ``adapters show`` prints it: signer, key, task, time and how far it was checked."""
    if "error" in sig:
        return f"unreadable signature ({sig['error']})"
    if sig.get("verified"):
        how = f"verified: trusted key {sig['verified']}"
    elif "refused" in sig:
        how = f"NOT trusted: {sig['refused']}"
    else:
        how = "declared, not verified (--trust verifies)"
    return f"{sig['signer']} ({sig['key_id']}, task {sig['task']}, {sig['time']}; {how})"


def library_mark(digest: str) -> dict[str, Any] | None:
    """The shipped library's mark of an adapter (``None`` if the library does not list it); a warning
    on stderr names the figure of one below the bar."""
    from policylib.library.marks import BELOW_BAR, adapter_marks

    found = adapter_marks().get(digest)
    if found is None:
        return None
    task, m = found
    text = f"{task}: {m.text()}"
    if m.verdict == BELOW_BAR:
        typer.echo(f"warning: the shipped library's {text}; selecting it still works", err=True)
    lo, hi = m.interval
    return {
        "task": task,
        "verdict": m.verdict,
        "successes": m.successes,
        "episodes": m.episodes,
        "wilson95": [lo, hi],
        "bar": m.bar,
        "text": text,
    }
