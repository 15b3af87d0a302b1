"""The tables of ``policylib bench network``: docs/benchmarks.md and docs/controller.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmarks.common import machine_note, md_table, write_section

__all__ = ["bounds_markdown", "markdown", "write_docs"]


def _ms(v: Any) -> str:
    """A time in ms; ``n/a`` where it does not apply, ``none`` where no reply came in time (NaN)."""
    if v is None:
        return "n/a"
    return "none" if v != v else f"{v:.1f}"


def _audit_ok(r: dict[str, Any]) -> str:
    a = r["audit"]
    ok = (
        a["late_executed"] == 0
        and a["nonfinite_executed"] == 0
        and a["executed_matches_steps"]
        and a["one_policy_action_per_good_reply"]
    )
    return "yes" if ok else "**no**"


def _transport(tls: bool) -> str:
    return (
        " Every link is the deployment's: mutual TLS with the certificates and configs of `policylib secure "
        "init`, the router enforcing the fleet's ACL."
        if tls
        else " Every link is plain TCP (no TLS, no access control)."
    )


def markdown(rows: list[dict[str, Any]], hz: float, short: bool, note: str | None = None, tls: bool = False) -> str:
    """The matrix of figures, one row per condition."""
    header = ["condition", "link", "acts", "misses", "holds", "SAFE_STOP", "to SAFE_STOP ms", "to reply ms"]
    header += ["to resume ms"]
    header += ["act p50 ms", "act p99 ms", "audit ok"]
    body = [
        [
            r["condition"],
            r["what"],
            r["acts"],
            r["misses"],
            r["holds"],
            r["safe_stops"],
            _ms(r["to_safe_stop_ms"]),
            _ms(r["to_first_reply_ms"]),
            _ms(r["to_resume_ms"]),
            _ms(r["act_p50_ms"]),
            _ms(r["act_p99_ms"]),
            _audit_ok(r),
        ]
        for r in rows
    ]
    lines = [
        f"`policylib bench network{' --short' if short else ''}{' --tls' if tls else ''}`: the fail-safe controller at {hz:g} Hz (deadline "
        "one period, K = 5, M = 10) on a real Meta-World environment, in its own network namespace, a client of "
        "a zenoh router in another, reaching it through the lab's TCP fault proxy; the policy server is a client "
        "of the router from a third namespace. Link conditions are made by the proxy (round trips; loss appears "
        "as TCP stalls); events follow a clean warm-up. `to SAFE_STOP` runs from the fault (0: the loop "
        "was stopped already); `to reply` from the heal (link up, router listening again, server continued) to "
        "the first good reply, the link's recovery; `to resume` to the first policy action executed, which also "
        "needs M good replies in a row (on a loaded machine, late replies delay it). `audit ok`: no executed action "
        "late or non-finite, one policy action per good reply." + _transport(tls),
        "",
        *md_table(header, body),
        "",
        f"Machine: {note or machine_note()}.",
    ]
    return "\n".join(lines)


def bounds_markdown(rows: list[dict[str, Any]], hz: float, tls: bool = False) -> str:
    """The measured bounds per link condition, for docs/controller.md."""
    header = ["condition", "link", "SAFE_STOP entries", "time to SAFE_STOP ms", "time to first reply ms"]
    header += ["time to resume ms", "act p99 ms"]
    body = [
        [
            r["condition"],
            r["what"],
            r["safe_stops"],
            _ms(r["to_safe_stop_ms"]),
            _ms(r["to_first_reply_ms"]),
            _ms(r["to_resume_ms"]),
            _ms(r["act_p99_ms"]),
        ]
        for r in rows
    ]
    return "\n".join(
        [
            f"Measured by `policylib bench network{' --tls' if tls else ''}` at {hz:g} Hz (K = 5, M = 10; docs/benchmarks.md has the "
            "whole matrix and the machine). Time to SAFE_STOP runs from the fault (0: stopped already); time to "
            "first reply (the link's recovery) and time to resume (the first policy action executed, after M good "
            "replies in a row) from the heal." + _transport(tls),
            "",
            *md_table(header, body),
        ]
    )


def record_markdown(r: dict[str, Any]) -> str:
    """The ``network`` (or ``network-tls``) section from its record (``rows``, ``hz``, ``short``, ``tls``,
    ``machine``: the machine and its load when it ran)."""
    return markdown(r["rows"], r["hz"], r["short"], note=r.get("machine"), tls=r.get("tls", False))


def write_docs(rows: list[dict[str, Any]], out: Path, hz: float, short: bool, tls: bool = False) -> None:
    """Write the ``network`` record and section of ``out`` and the ``network-bounds`` section of
    docs/controller.md (``network-tls`` and ``network-bounds-tls`` over TLS)."""
    from benchmarks.render import publish

    suffix = "-tls" if tls else ""
    record = {"rows": rows, "hz": hz, "short": short, "tls": tls, "machine": machine_note()}  # the run's machine
    publish(Path(out), f"network{suffix}", record)
    controller = Path(out).parent / "controller.md"
    heading = "## Measured bounds per link condition" + (" over TLS" if tls else "")
    write_section(controller, f"network-bounds{suffix}", bounds_markdown(rows, hz, tls), heading=heading)
