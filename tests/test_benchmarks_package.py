"""The benchmarks live beside the product: not in the robot wheel, found by ``policylib bench``,
and docs/benchmarks.md is rendered from their JSON records."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from service_helpers import subprocess_env

from benchmarks.render import SECTIONS, portable, record_path, render_all, save

REPO = Path(__file__).resolve().parents[1]


def _copy_checkout(dest: Path) -> Path:
    """The packaging sources of this checkout (benchmarks included, to show they stay out)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "tmp", "locks", "quarantine", "runtime")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dest / name)
    for name in ("policylib", "adapters_store", "supervisor", "benchmarks"):
        shutil.copytree(REPO / name, dest / name, ignore=ignore)
    return dest


def test_the_robot_wheel_holds_no_benchmark_code(tmp_path: Path) -> None:
    (tmp_path / "src").mkdir()
    src = _copy_checkout(tmp_path / "src")
    out = tmp_path / "wheel"
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    [wheel] = out.glob("policylib-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {"policylib", "adapters_store", "supervisor"} <= tops and "benchmarks" not in tops
    assert not [n for n in names if "bench" in n.split("/")[-1] or "/bench/" in n or "diagnostics" in n]
    assert "policylib/serve/server.py" in names and "policylib/cli/app.py" in names


def test_bench_without_the_benchmarks_says_how_to_get_them() -> None:
    code = (
        "import sys; sys.modules['benchmarks'] = None; sys.argv = ['policylib', 'bench', 'store', '--n', '1']\n"
        "from policylib.cli.app import main; main()"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=subprocess_env())
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "error: the benchmarks are not installed: they live in a policylib checkout, "
        "`pip install -e ./benchmarks` there (scripts/setup.sh does)"
    ]


def test_records_are_portable_json() -> None:
    import numpy as np

    rec = portable({1: np.float32(0.5), "a": (np.arange(2),), "p": Path("/tmp/x/venv"), "s": {"b", "a"}})
    assert rec == {"1": 0.5, "a": [[0, 1]], "p": "venv", "s": ["a", "b"]}
    assert portable({"nan": float("nan"), "note": "/ with spaces stays"}) == {
        "nan": None,
        "note": "/ with spaces stays",
    }
    with pytest.raises(KeyError, match="no benchmark section 'nope'"):
        save(Path("docs/benchmarks.md"), "nope", {})


def test_the_document_is_rendered_again_from_the_records(tmp_path: Path) -> None:
    from benchmarks.store import run_store_bench

    md = tmp_path / "benchmarks.md"
    res = run_store_bench(md, n=2, show=False)
    first = md.read_text()
    record = json.loads(record_path(md, "store").read_text())
    assert record["get_verified"] == res["get_verified"] and record["n"] == 2
    assert f"{res['get_verified']['p99_ms']:.3f}" in first  # the figure the section reports
    md.unlink()
    assert render_all(md) == ["store"] and md.read_text() == first
    assert {"train", "store", "serve", "serve-load", "fleet", "soak", "install", "serve-rate", "rollout"} <= set(
        SECTIONS
    )
