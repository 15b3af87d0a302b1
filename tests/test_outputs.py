"""Reports and benchmarks write to the tracked docs only with ``--docs``; otherwise to
``my-runs/docs/`` (git-ignored) or ``--out``. Run in a scratch working directory, as a fresh
clone would."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from policylib.cli.app import app
from policylib.cli.outputs import DOCS_DIR, SCRATCH_DOCS_DIR, docs_output
from policylib.exitcodes import EXIT_USAGE

REPO = Path(__file__).resolve().parents[1]


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


def test_docs_output_chooses_out_then_docs_then_the_scratch_mirror(tmp_path):
    assert docs_output(tmp_path / "b.md", False, "benchmarks.md") == tmp_path / "b.md"
    assert docs_output(None, True, "benchmarks.md") == DOCS_DIR / "benchmarks.md"
    assert docs_output(None, False, "report") == SCRATCH_DOCS_DIR / "report"
    assert docs_output(None, False) == SCRATCH_DOCS_DIR
    with pytest.raises(typer.Exit) as info:
        docs_output(tmp_path, True)
    assert info.value.exit_code == EXIT_USAGE


def test_the_scratch_mirror_is_ignored_by_git():
    p = subprocess.run(
        ["git", "check-ignore", "-q", str(SCRATCH_DOCS_DIR / "benchmarks.md")], cwd=REPO, capture_output=True
    )
    assert p.returncode == 0, "my-runs/ is not in .gitignore"


def test_bench_store_writes_docs_only_with_docs(tmp_path, monkeypatch):
    pytest.importorskip("benchmarks.cli")
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["bench", "store", "--n", "5"])
    assert res.exit_code == 0, res.output
    assert _files(tmp_path) == {"my-runs/docs/benchmarks.md", "my-runs/docs/benchmarks/store.json"}
    assert "<!-- bench:store:start -->" in (tmp_path / "my-runs/docs/benchmarks.md").read_text()
    assert json.loads((tmp_path / "my-runs/docs/benchmarks/store.json").read_text())
    res = CliRunner().invoke(app, ["bench", "render"])  # the records of the scratch mirror, again
    assert res.exit_code == 0 and "rendered store into my-runs/docs/benchmarks.md" in res.stdout, res.output
    res = CliRunner().invoke(app, ["bench", "render", "--docs"])  # the tracked docs: no record here
    assert res.exit_code == EXIT_USAGE and "no benchmark records beside docs/benchmarks.md" in res.stderr
    res = CliRunner().invoke(app, ["bench", "render", "--docs", "--out", "x.md"])
    assert res.exit_code == EXIT_USAGE and "--out and --docs name two places" in res.stderr


def test_report_writes_docs_only_with_docs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    res = CliRunner().invoke(app, ["report", "--runs", "runs"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == "my-runs/docs/reproduction.md"
    assert not (tmp_path / "docs").exists()
    for sub in ("params", "storage", "flops"):
        res = CliRunner().invoke(app, ["report", sub, "--docs", "--out", "x"])
        assert res.exit_code == EXIT_USAGE and "--out and --docs name two places" in res.stderr, sub
    res = CliRunner().invoke(app, ["report", "--docs", "storage"])
    assert res.exit_code == EXIT_USAGE and "--docs and --out go after `report storage`" in res.stderr
    assert not (tmp_path / "docs").exists()


def test_every_bench_command_and_library_frames_take_docs():
    pytest.importorskip("benchmarks.cli")
    import typer.main

    group = typer.main.get_command(app)
    commands = [("bench", n, c) for n, c in group.commands["bench"].commands.items()]
    commands.append(("library", "frames", group.commands["library"].commands["frames"]))
    missing = [f"{g} {n}" for g, n, c in commands if "docs" not in {p.name for p in c.params}]
    assert not missing, f"write into the tracked docs without --docs: {missing}"
