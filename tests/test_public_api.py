"""The public API: every exported name resolves to the object that defines it, in any import
order (each order in a fresh interpreter), and the examples use nothing else."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest
from service_helpers import subprocess_env

REPO = Path(__file__).resolve().parents[1]
#: the modules the examples may import from: the package, its serving side and its bottom rooms
PUBLIC_MODULES = {"policylib", "policylib.serve", "policylib.errors", "policylib.spec", "policylib.stats"}
#: and the supervisor's library (a client of the wire contract of its own)
PUBLIC_MODULES |= {"supervisor.api", "supervisor.rollout"}

#: resolves every public name after the imports of one order; prints each name's identity and
#: whether it is the very object its defining module holds
_PROBE = """
import importlib, json, sys
for stmt in sys.argv[1:]:
    exec(stmt)
import policylib, policylib.serve
out = {}
for pkg in (policylib, policylib.serve):
    for name in pkg.__all__:
        if name == "__version__":
            continue
        obj = getattr(pkg, name)
        if isinstance(obj, type(sys)):
            out[f"{pkg.__name__}.{name}"] = ["module", obj.__name__, obj is sys.modules[obj.__name__]]
        else:
            home = importlib.import_module(pkg._EXPORTS[name])
            ident = f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}"
            out[f"{pkg.__name__}.{name}"] = [ident, pkg._EXPORTS[name], obj is getattr(home, name)]
print(json.dumps(out, sort_keys=True))
"""

ORDERS = {
    "package first": [],
    "train config first": ["import policylib.train.config", "import policylib.train.loop"],
    "serving side first": ["from policylib.serve import *", "import policylib.serve.controller.runner"],
    "deep modules first": ["import policylib.serve.client", "import policylib.train", "from policylib import train"],
}


def _resolve(orders: dict[str, list[str]]) -> dict[str, dict[str, list]]:
    """Each order's resolved names, the interpreters running side by side."""
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", _PROBE, *order],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=subprocess_env(),
        )
        for name, order in orders.items()
    }
    seen = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, (name, err[-3000:])
        seen[name] = json.loads(out.strip().splitlines()[-1])
    return seen


def test_public_names_resolve_to_one_object_in_any_import_order() -> None:
    seen = _resolve(ORDERS)
    first = seen["package first"]
    assert first["policylib.train"] == ["module", "policylib.train", True]  # the subpackage, never a function
    assert first["policylib.train_policy"][0] == "policylib.train.loop.train_policy"
    assert first["policylib.Controller"][0] == "policylib.serve.controller.runner.Controller"
    assert first["policylib.serve.Controller"] == first["policylib.Controller"]
    assert {"policylib.serve.PolicyClient", "policylib.serve.PolicyServer", "policylib.serve.Runtime"} <= set(first)
    for order, names in seen.items():
        assert names == first, order
        assert all(same for *_, same in names.values()), order


def _imports(path: Path) -> list[tuple[str, str]]:
    """(module, name) of every import in a file (name ``""`` for ``import module``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, "") for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            out += [(node.module, a.name) for a in node.names]
    return out


@pytest.mark.parametrize("path", sorted((REPO / "examples").glob("*.py")), ids=lambda p: p.name)
def test_examples_import_only_the_public_api(path: Path) -> None:
    ours = [(m, n) for m, n in _imports(path) if m.split(".")[0] in ("policylib", "adapters_store", "supervisor")]
    assert ours, "an example of policylib imports policylib"
    private = [f"{m}:{n}" for m, n in ours if m not in PUBLIC_MODULES or n.startswith("_")]
    assert not private, f"{path.name} imports outside the public API: {private}"


def test_the_example_check_catches_a_private_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("from policylib.serve.hostqos import CONTROLLER_SPIN_US\nfrom policylib import _EXPORTS\n")
    with pytest.raises(AssertionError, match=r"policylib.serve.hostqos:CONTROLLER_SPIN_US.*policylib:_EXPORTS"):
        test_examples_import_only_the_public_api(bad)
