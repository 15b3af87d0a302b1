"""The shape of the code base: small modules and functions, no import cycles, cheap imports,
and docs that describe the product."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import grimp
import networkx as nx
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("policylib", "adapters_store", "supervisor", "benchmarks")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(REPO)))
def test_module_is_small(path: Path) -> None:
    n = len(path.read_text("utf-8").splitlines())
    assert n <= MAX_MODULE_LINES, f"{path.relative_to(REPO)} has {n} lines (limit {MAX_MODULE_LINES})"


def test_functions_are_small() -> None:
    long = []
    for path in [*_sources(), *sorted((REPO / "examples").glob("*.py")), *sorted((REPO / "scripts").glob("*.py"))]:
        for node in ast.walk(ast.parse(path.read_text("utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "functions over the limit:\n" + "\n".join(long)


def test_no_import_cycles() -> None:
    """Module-level and function-level imports, within and across packages, form no cycle."""
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False)
    g = nx.DiGraph()
    for mod in graph.modules:
        for dep in graph.find_modules_directly_imported_by(mod):
            # a package importing its own submodule (``__init__`` re-exports) is containment, not a cycle
            if not dep.startswith(mod + "."):
                g.add_edge(mod, dep)
    cycles = [sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1]
    assert not cycles, f"import cycles: {cycles}"


def test_import_policylib_is_cheap() -> None:
    code = "import sys, policylib, policylib.serve.runtime, policylib.serve.server; print(sorted(m for m in ('torch', 'stable_baselines3', 'gymnasium', 'metaworld') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]"


def test_public_api_resolves() -> None:
    import policylib

    for name in policylib.__all__:
        assert getattr(policylib, name) is not None, name
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        _ = policylib.nope


HISTORY = re.compile(
    r"\bsession [0-9]|\bsessions? [0-9]+[-–][0-9]|\bissue (#|[0-9])|\bSTATUS\.md\b|this machine's disk|\bRuntimeError_\b",
    re.IGNORECASE,
)


def _prose_files() -> list[Path]:
    files = [REPO / "README.md", REPO / "runs" / "plan.yaml", *sorted((REPO / "docs").rglob("*.md"))]
    files += [*sorted((REPO / "examples").iterdir()), *sorted((REPO / "docker").iterdir())]
    return [p for p in [*files, *_sources()] if p.is_file() and p.suffix != ".png"]


def test_no_development_history_in_product_text() -> None:
    hits = []
    for path in _prose_files():
        for i, line in enumerate(path.read_text("utf-8", errors="replace").splitlines(), 1):
            if HISTORY.search(line):
                hits.append(f"{path.relative_to(REPO)}:{i}: {line.strip()[:100]}")
    assert not hits, "development history in product text:\n" + "\n".join(hits)
