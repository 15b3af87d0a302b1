"""Where reports and benchmarks write: the tracked ``docs/`` only when asked (``--docs``).

A fresh clone that runs ``policylib report storage`` or ``policylib bench store`` measures other
numbers than the committed ones; without ``--docs`` (or an explicit ``--out``) they go to
``my-runs/docs/`` (git-ignored), a mirror of ``docs/``: ``my-runs/docs/report/storage.md``,
``my-runs/docs/benchmarks.md`` and its records in ``my-runs/docs/benchmarks/``. Used by
``policylib report`` and by ``policylib bench``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from policylib.exitcodes import fail

#: The tracked docs directory (relative to the working directory, a checkout's root).
DOCS_DIR = Path("docs")
#: The mirror of ``docs/`` that reports and benchmarks write into by default (``my-runs/`` is git-ignored).
SCRATCH_DOCS_DIR = Path("my-runs") / "docs"
#: ``--docs``: write into the tracked docs.
DOCS_OPTION: Any = typer.Option(
    False, "--docs", help=f"Write into the tracked {DOCS_DIR}/ (default: {SCRATCH_DOCS_DIR}/, or --out)."
)


def out_option(relative: str, what: str) -> Any:
    """``--out PATH`` (default: ``relative`` under :data:`SCRATCH_DOCS_DIR`, or :data:`DOCS_DIR` with ``--docs``).

    :param relative: the path under the docs directory, e.g. ``"benchmarks.md"``.
    :param what: what the path is, for the help text.
    """
    return typer.Option(
        None,
        "--out",
        help=f"{what} (default: {SCRATCH_DOCS_DIR / relative}; with --docs: {DOCS_DIR / relative}).",
        show_default=False,
    )


def docs_output(out: Path | None, docs: bool, relative: str | Path = "") -> Path:
    """The path a report or benchmark writes: ``out``, else ``relative`` under ``docs/`` (``--docs``) or ``my-runs/docs/``.

    :param out: the ``--out`` value.
    :param docs: the ``--docs`` value.
    :param relative: the path under the docs directory (``""``: the directory itself).
    :raises typer.Exit: both ``--out`` and ``--docs`` (exit 2, one ``error:`` line).
    :return: the path.
    """
    if out is not None and docs:
        fail("--out and --docs name two places to write: give one")
    if out is not None:
        return Path(out)
    return (DOCS_DIR if docs else SCRATCH_DOCS_DIR) / relative
