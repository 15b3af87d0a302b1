"""``policylib bench install``: size accounting, the source copy, the ``serve`` start-up probe and the report.

The start-up probe runs the real ``python -m policylib serve`` of the current environment on
loopback; the robot install itself (a new virtual environment and ``pip install`` from PyPI)
is the ``slow`` test.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from benchmarks.install import (
    FULL,
    ROBOT,
    Venv,
    largest_entries,
    measure_startups,
    run_install_bench,
    seeded_store,
    source_copy,
    summarize,
    tree_size,
)
from benchmarks.install_report import render
from policylib.errors import ConfigError, PolicylibError

REPO = Path(__file__).resolve().parents[1]


def _write(path: Path, n_bytes: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * n_bytes)
    return path


def test_tree_size_counts_regular_files_once(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.bin", 100)
    _write(tmp_path / "sub" / "b.bin", 30)
    _write(tmp_path / "sub" / "deeper" / "c.bin", 7)
    os.link(a, tmp_path / "sub" / "a-hardlink.bin")  # the same file: counted once
    os.symlink(a, tmp_path / "a-symlink.bin")  # not counted, not followed
    os.symlink(tmp_path / "sub", tmp_path / "sub-symlink")
    assert tree_size(tmp_path) == (137, 3)
    assert tree_size(tmp_path / "sub").bytes == 137  # the hard link's target is outside: it counts here
    assert tree_size(tmp_path / "missing") == (0, 0)


def test_largest_entries_are_sorted_by_size(tmp_path: Path) -> None:
    _write(tmp_path / "big" / "x.so", 500)
    _write(tmp_path / "big" / "y.py", 50)
    _write(tmp_path / "small.py", 20)
    _write(tmp_path / "mid-1.0.dist-info" / "RECORD", 90)
    os.symlink(tmp_path / "big", tmp_path / "link")
    assert largest_entries(tmp_path, k=2) == [("big", 550), ("mid-1.0.dist-info", 90)]
    assert [name for name, _ in largest_entries(tmp_path)] == ["big", "mid-1.0.dist-info", "small.py"]


def test_source_copy_leaves_out_caches_and_store_workdirs(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    _write(repo / "pyproject.toml", 10)
    _write(repo / "README.md", 10)
    _write(repo / "policylib" / "__init__.py", 10)
    _write(repo / "policylib" / "__pycache__" / "__init__.cpython-311.pyc", 10)
    _write(repo / "policylib" / "library" / "data" / "store" / "objects" / "ab" / "cd", 10)
    _write(repo / "policylib" / "library" / "data" / "store" / "tmp" / "partial", 10)
    _write(repo / "policylib" / "library" / "data" / "store" / "locks" / "lock", 10)
    _write(repo / "adapters_store" / "store.py", 10)
    _write(repo / "runs" / "base" / "big.zip", 10)  # not a package source
    _write(repo / "build" / "lib" / "policylib" / "old.py", 10)  # an earlier build's output
    dest = source_copy(repo, tmp_path / "copy")
    files = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert files == [
        "README.md",
        "adapters_store/store.py",
        "policylib/__init__.py",
        "policylib/library/data/store/objects/ab/cd",
        "pyproject.toml",
    ]


def test_source_copy_refuses_a_directory_that_is_not_a_checkout(tmp_path: Path) -> None:
    with pytest.raises(PolicylibError, match="not a policylib checkout"):
        source_copy(tmp_path, tmp_path / "copy")


def test_repeat_below_one_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="repeat must be >= 1"):
        run_install_bench(tmp_path / "b.md", repeat=0, show=False)
    assert not (tmp_path / "b.md").exists()


def test_startup_probe_of_the_current_environment(tmp_path: Path) -> None:
    template, task = seeded_store(tmp_path / "template")
    ticks = []
    env = Venv(Path(sys.prefix), Path(sys.executable))
    runs = measure_startups({FULL: env}, template, task, tmp_path, repeat=1, warmup=0, on_start=lambda: ticks.append(1))
    assert ticks == [1]
    [res] = runs[FULL]
    assert res["active_task"] == task
    assert res["seconds"] > 0
    if Path("/proc/self/maps").exists():
        assert res["torch_loaded"] is False  # `serve` imports no torch, even where torch is installed
        assert res["rss_mib"] > 0
    summary = summarize(runs[FULL])
    assert summary["n"] == 1 and summary["p50_s"] == summary["p99_s"] == res["seconds"]
    assert not list(tmp_path.glob("store-*"))  # each start's store copy is removed


def _fake_env(site_mb: int, torch: str | None, seconds: list[float]) -> dict:
    startup = summarize(
        [{"seconds": s, "rss_mib": 80.0, "torch_loaded": False, "active_task": "reach-v3"} for s in seconds]
    )
    largest = [("torch", site_mb * 10**6 // 2)] if torch else [("numpy", site_mb * 10**6 // 4)]
    return {
        "python": "3.11.7",
        "torch": torch,
        "site_bytes": site_mb * 10**6,
        "site_files": 1000 * site_mb,
        "venv_bytes": site_mb * 10**6 + 10**6,
        "venv_files": 1000 * site_mb + 50,
        "largest": largest,
        "startup": startup,
    }


def test_render_states_both_installs_and_the_machine() -> None:
    res = {
        "date": "2026-01-01 00:00",
        "machine": "some CPU (x86_64), 2 cores, load average 1.00 at start",
        "note": "A remark on the machine.",
        "task": "reach-v3",
        "warmup": 1,
        "poll_s": 0.02,
        "pip_install_s": 42.0,
        "envs": {ROBOT: _fake_env(100, None, [1.0, 1.2, 1.1]), FULL: _fake_env(1500, "2.13.0+cpu", [2.0, 2.4, 2.2])},
    }
    md = render(res)
    assert "some CPU (x86_64)" in md  # the machine
    rows = {line.split(" | ")[0]: line.split(" | ")[1:] for line in md.splitlines() if line.startswith("| ")}
    assert rows["| installed size, site-packages (MB)"] == ["100", "1,500 |"]
    assert rows["| torch importable"] == ["no", "yes |"] and rows["| torch mapped by `serve`"] == ["no", "no |"]
    assert rows["| `serve` start to first status, p50 (s)"] == ["1.10", "2.20 |"]
    assert "**15x**" in md and "2.13.0+cpu" in md


@pytest.mark.slow
def test_robot_install_serves_without_torch(tmp_path: Path) -> None:
    """A new virtual environment, ``pip install`` of this checkout (from PyPI), then the whole benchmark."""
    out = tmp_path / "benchmarks.md"
    res = run_install_bench(out, venv=tmp_path / "robot", repeat=1, repo=REPO, show=False)
    robot, full = res["envs"][ROBOT], res["envs"][FULL]
    assert robot["torch"] is None
    assert Path(robot["policylib"]).is_relative_to(tmp_path / "robot")  # the install, not the checkout
    assert robot["startup"]["n"] == 1 and robot["startup"]["torch_loaded"] in (False, None)
    assert robot["site_bytes"] < full["site_bytes"]
    text = out.read_text()
    assert "<!-- bench:install:start -->" in text and "| torch importable | no |" in text
    assert (tmp_path / "robot").is_dir()  # a given --venv is kept
