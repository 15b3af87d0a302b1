"""The renderer: benchmark records (JSON) to the sections of ``docs/benchmarks.md``.

A benchmark returns its figures as a dict; :func:`publish` writes them as a JSON record
(``<doc dir>/benchmarks/<section>.json``, beside the document) and renders that record into the
document's section. ``policylib bench render`` renders every section that has a record, so the
document is always a function of the committed records. Records hold no absolute paths: a path
of the machine the run was on is kept as its last component.
"""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path
from typing import Any

from benchmarks.common import BENCH_MD, write_section

#: section name -> (module, markdown function of the record, heading above a new section)
SECTIONS: dict[str, tuple[str, str, str | None]] = {
    "train": ("benchmarks.train", "render_train", None),
    "store": ("benchmarks.store", "markdown", "## Store"),
    "serve": ("benchmarks.serve_report", "markdown", "## Serve"),
    "serve-load": ("benchmarks.serve_report", "load_markdown", "## Serve under load"),
    "fleet": ("benchmarks.fleet", "markdown", "## Fleet: many robots per process"),
    "soak": ("benchmarks.soak_report", "markdown", "## Soak"),
    "install": ("benchmarks.install_report", "render", None),
    "serve-rate": ("benchmarks.rate", "markdown", "## Serve at the robot's rate"),
    "rollout": ("benchmarks.rollout", "markdown", "## Rollout: one publish to many robots"),
    "network": ("benchmarks.network_report", "record_markdown", "## Network: real links, real faults"),
    "network-tls": ("benchmarks.network_report", "record_markdown", "## Network over TLS: real links, real faults"),
    "prefetch": ("benchmarks.prefetch", "markdown", "## Prefetch: switches inside a plan"),
}


def record_path(out_md: Path, name: str) -> Path:
    """Where the record of section ``name`` of the document ``out_md`` lives."""
    return Path(out_md).parent / "benchmarks" / f"{name}.json"


def portable(obj: Any) -> Any:
    """``obj`` as plain JSON values: NumPy scalars and arrays, tuples, paths and sets converted,
    absolute paths cut to their last component, non-finite floats as ``None``."""
    if isinstance(obj, dict):
        return {str(k): portable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [portable(v) for v in (sorted(obj, key=str) if isinstance(obj, (set, frozenset)) else obj)]
    if hasattr(obj, "tolist"):  # NumPy arrays and scalars
        return portable(obj.tolist())
    if isinstance(obj, Path):
        obj = str(obj)
    if isinstance(obj, str) and obj.startswith("/") and len(obj) > 1 and " " not in obj:
        return Path(obj).name
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def save(out_md: Path, name: str, res: dict[str, Any]) -> Path:
    """Write the record of section ``name`` (atomically) and return its path."""
    from adapters_store.fsio import atomic_write_text

    if name not in SECTIONS:
        raise KeyError(f"no benchmark section {name!r} (known: {', '.join(SECTIONS)})")
    path = record_path(out_md, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(portable(res), indent=1, sort_keys=True) + "\n")
    return path


def render(out_md: Path, name: str) -> None:
    """Render the record of section ``name`` into its section of ``out_md``.

    :raises FileNotFoundError: the section has no record.
    """
    module, function, heading = SECTIONS[name]
    res = json.loads(record_path(out_md, name).read_text("utf-8"))
    markdown = getattr(importlib.import_module(module), function)(res)
    write_section(Path(out_md), name, markdown, heading=heading)


def publish(out_md: Path, name: str, res: dict[str, Any]) -> None:
    """Save ``res`` as the record of section ``name``, then render the section from that record."""
    save(out_md, name, res)
    render(out_md, name)


def render_all(out_md: Path = BENCH_MD) -> list[str]:
    """Render every section of ``out_md`` that has a record; return their names."""
    done = [name for name in SECTIONS if record_path(out_md, name).exists()]
    for name in done:
        render(out_md, name)
    return done
