"""CLI tests of policylib.cli.store, mounted on a test app (independent of policylib/cli.py)."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import store_helpers as h
import typer
from typer.testing import CliRunner

from adapters_store import Store, digest_of, formats
from policylib.cli.add import add_adapter_cmd, add_base_cmd
from policylib.cli.store import adapters_app

ROOT = Path(__file__).resolve().parents[1]

app = typer.Typer()
app.add_typer(adapters_app, name="adapters")
app.command("add-adapter")(add_adapter_cmd)
app.command("add-base")(add_base_cmd)
runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def assert_error(res, code: int, match: str) -> None:
    assert res.exit_code == code, (res.exit_code, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: ") and match in lines[0], lines[0]
    assert "Traceback" not in res.stderr + res.stdout


@pytest.fixture()
def env(tmp_path: Path) -> dict[str, Path]:
    base = h.make_base()
    files = {
        "store": tmp_path / "store",
        "base": tmp_path / "base.safetensors",
        "a1": tmp_path / "a1.safetensors",
        "a2": tmp_path / "a2.safetensors",
    }
    files["base"].write_bytes(base)
    files["a1"].write_bytes(h.make_adapter(base, seed=1, task="reach-v3"))
    files["a2"].write_bytes(h.make_adapter(base, seed=2, task="reach-v3"))
    return files


def _json(res) -> object:
    assert res.exit_code == 0, (res.stdout, res.stderr)
    return json.loads(res.stdout)


def test_happy_path(env: dict[str, Path]) -> None:
    S = ("--store", env["store"])
    out = _json(run("add-base", env["base"], *S, "--json"))
    assert out["kind"] == "base" and out["digest"] == digest_of(env["base"].read_bytes())
    res = run("add-base", env["base"], *S)
    assert res.exit_code == 0 and "already stored" in res.stdout
    dry = _json(run("add-adapter", env["a1"], "--task", "reach-v3", *S, "--dry-run", "--json"))
    assert dry["dry_run"] and Store(env["store"]).refs() == {}
    a1 = _json(run("add-adapter", env["a1"], "--task", "reach-v3", *S, "--json"))
    a2 = _json(run("add-adapter", env["a2"], "--task", "reach-v3", *S, "--json"))
    assert a2["previous"] == a1["digest"]
    listing = _json(run("adapters", "list", *S, "--json"))
    assert listing == [
        {"task": "reach-v3", "digest": a2["digest"], "kind": "adapter", "size": env["a2"].stat().st_size}
    ]
    every = _json(run("adapters", "list", "--all", *S, "--json"))
    assert {o["digest"] for o in every} == {out["digest"], a1["digest"], a2["digest"]}
    res = run("adapters", "list", *S)
    assert res.exit_code == 0 and "reach-v3" in res.stdout and a2["digest"] in res.stdout
    shown = _json(run("adapters", "show", "reach-v3", *S, "--json"))
    assert shown["digest"] == a2["digest"] and shown["tasks"] == ["reach-v3"] and shown["meta"]["rank"] == 2
    assert shown["base_digest"] == out["digest"]
    shown2 = _json(run("adapters", "show", a2["digest"][:16], *S, "--json"))
    assert shown2["digest"] == a2["digest"]
    res = run("adapters", "show", "reach-v3", *S)
    assert res.exit_code == 0 and "kind:    adapter" in res.stdout
    hist = _json(run("adapters", "history", "reach-v3", *S, "--json"))
    assert [e["digest"] for e in hist["entries"]] == [a1["digest"], a2["digest"]]
    res = run("adapters", "history", "reach-v3", *S)
    assert res.exit_code == 0 and "set" in res.stdout
    rb = _json(run("adapters", "rollback", "reach-v3", *S, "--json"))
    assert rb == {"task": "reach-v3", "digest": a1["digest"], "previous": a2["digest"]}
    rb = _json(run("adapters", "rollback", "reach-v3", "--to", a2["digest"], *S, "--json"))
    assert rb["digest"] == a2["digest"]
    ver = _json(run("adapters", "verify", *S, "--json"))
    assert ver["ok"] and ver["objects"] == 3
    res = run("adapters", "verify", *S)
    assert res.exit_code == 0 and res.stdout.startswith("ok:")
    rm = _json(run("adapters", "rm", "reach-v3", *S, "--json"))
    assert rm == {"task": "reach-v3", "removed": a2["digest"]}
    gc = _json(run("adapters", "gc", "--grace", "0", *S, "--json"))
    assert gc["removed"] == []  # history still names them
    gc = _json(run("adapters", "gc", "--grace", "0", "--prune-history", "--dry-run", *S, "--json"))
    assert len(gc["removed"]) == 3 and gc["dry_run"]
    res = run("adapters", "gc", "--grace", "0", "--prune-history", *S)
    assert res.exit_code == 0 and "3 object(s) removed" in res.stdout
    assert _json(run("adapters", "list", *S, "--json")) == []


def test_env_var_store(env: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("POLICYLIB_STORE", str(env["store"]))
    assert run("add-base", env["base"]).exit_code == 0
    assert Store(env["store"]).objects() == [digest_of(env["base"].read_bytes())]


@pytest.mark.parametrize("name", ["../x", "a/../../etc", "..", "/abs", "a\x00b", "a\\b", "x" * 129, ".x"])
def test_invalid_task_names(env: dict[str, Path], name: str) -> None:
    S = ("--store", env["store"])
    run("add-base", env["base"], *S)
    assert_error(run("add-adapter", env["a1"], "--task", name, *S), 2, "invalid task name")
    for cmd in ("history", "rollback", "rm", "show"):
        assert_error(run("adapters", cmd, name, *S), 2, "invalid task name")
    assert Store(env["store"]).refs() == {}
    assert sorted(p.name for p in env["store"].parent.iterdir()) == sorted(
        ["store", "base.safetensors", "a1.safetensors", "a2.safetensors"]
    )


def test_empty_task_name(env: dict[str, Path]) -> None:
    assert_error(run("add-adapter", env["a1"], "--task", "", "--store", env["store"]), 2, "must not be empty")


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _bad_files(env: dict[str, Path], tmp: Path) -> list[tuple[Path, str]]:
    base = env["base"].read_bytes()
    meta, t = h.base_meta(), h.base_tensors(h.base_meta())
    nan = {k: v.copy() for k, v in t.items()}
    nan["log_std"][0] = np.nan
    f64 = dict(t, log_std=t["log_std"].astype(np.float64))
    shape = dict(t, **{"action_net.weight": np.zeros((3, 8), np.float32)})
    extra = dict(t, bogus=np.zeros(1, np.float32))
    missing = {k: v for k, v in t.items() if k != "obs_rms.mean"}
    md = formats.make_metadata("base", meta)
    del md[formats.META_KEY]
    m2 = dict(meta)
    del m2["act_dim"]
    hdr, body = h.split(base)
    first = min((k for k in hdr if k != "__metadata__"), key=lambda k: hdr[k]["data_offsets"][0])
    hdr[first]["data_offsets"] = [hdr[first]["data_offsets"][0] + 4, hdr[first]["data_offsets"][1] + 4]
    return [
        (_write(tmp / "text.txt", b"not a model at all"), "not a safetensors file"),
        (_write(tmp / "big.st", struct.pack("<Q", 2 << 20) + b"{}"), "header too large"),
        (_write(tmp / "trunc.st", base[:-100]), "truncated"),
        (_write(tmp / "offs.st", h.raw_safetensors(hdr, body)), "bad data_offsets"),
        (_write(tmp / "f64.st", h.to_bytes("base", meta, f64)), "wrong dtype"),
        (_write(tmp / "shape.st", h.to_bytes("base", meta, shape)), "wrong shape"),
        (_write(tmp / "extra.st", h.to_bytes("base", meta, extra)), "unknown tensor name"),
        (_write(tmp / "missing.st", h.to_bytes("base", meta, missing)), "missing tensor"),
        (_write(tmp / "nan.st", h.to_bytes("base", meta, nan)), "non-finite"),
        (_write(tmp / "nometa.st", h.to_bytes("base", meta, t, metadata=md)), "missing metadata key 'policylib.meta'"),
        (_write(tmp / "noact.st", h.to_bytes("base", m2, t)), "missing metadata key 'act_dim'"),
    ]


def test_add_base_validation_failures(env: dict[str, Path], tmp_path: Path) -> None:
    S = ("--store", env["store"])
    for f, match in _bad_files(env, tmp_path):
        res = run("add-base", f, *S)
        assert_error(res, 2, match)
        assert str(f) in res.stderr  # says where
    assert Store(env["store"]).objects() == []
    assert_error(run("add-base", env["a1"], *S), 2, "wrong kind: expected a base")
    assert_error(run("add-base", tmp_path / "nope.st", *S), 2, f"no such file: {tmp_path / 'nope.st'}")
    assert_error(run("add-base", tmp_path, *S), 2, "is a directory")


def test_add_adapter_failures(env: dict[str, Path], tmp_path: Path) -> None:
    S = ("--store", env["store"])
    assert_error(run("add-adapter", env["a1"], "--task", "reach-v3", *S), 2, "is not in the store")
    assert_error(run("add-adapter", env["a1"], "--task", "reach-v3", "--dry-run", *S), 2, "is not in the store")
    res = run("add-adapter", env["a1"], "--task", "reach-v3", "--base", env["base"], *S, "--json")
    assert res.exit_code == 0, res.stderr
    assert_error(run("add-adapter", env["base"], "--task", "reach-v3", *S), 2, "wrong kind: expected an adapter")
    other_meta = h.base_meta(obs_dim=6)
    meta = h.adapter_meta(env["base"].read_bytes(), task="reach-v3")
    bad = _write(tmp_path / "dims.st", h.to_bytes("adapter", meta, h.adapter_tensors(meta, other_meta)))
    assert_error(run("add-adapter", bad, "--task", "reach-v3", *S), 2, "adapter dims do not match base")
    assert_error(run("add-adapter", tmp_path / "nope.st", "--task", "reach-v3", *S), 2, "no such file")
    for f, match in _bad_files(env, tmp_path)[:4]:
        assert_error(run("add-adapter", f, "--task", "reach-v3", *S), 2, match)
    assert len(Store(env["store"]).history("reach-v3")) == 1


def test_lookup_failures(env: dict[str, Path]) -> None:
    S = ("--store", env["store"])
    Store(env["store"])  # an empty store (a missing one is refused: see test_a_missing_store_is_refused)
    assert_error(run("adapters", "show", "nope", *S), 2, "unknown task 'nope'")
    assert_error(run("adapters", "history", "nope", *S), 2, "unknown task 'nope'")
    assert_error(run("adapters", "rm", "nope", *S), 2, "unknown task 'nope'")
    assert_error(run("adapters", "rollback", "nope", *S), 2, "unknown task")
    assert_error(run("adapters", "show", "sha256:" + "0" * 64, *S), 2, "not found")
    assert_error(run("adapters", "show", "sha256:zz", *S), 2, "invalid digest")
    run("add-base", env["base"], *S)
    run("add-adapter", env["a1"], "--task", "reach-v3", *S)
    assert_error(run("adapters", "rollback", "reach-v3", *S), 1, "no earlier version")
    assert_error(run("adapters", "rollback", "reach-v3", "--to", "sha256:" + "0" * 64, *S), 2, "not in the history")


def test_corruption_is_reported(env: dict[str, Path]) -> None:
    S = ("--store", env["store"])
    run("add-base", env["base"], *S)
    d = _json(run("add-adapter", env["a1"], "--task", "reach-v3", *S, "--json"))["digest"]
    p = Store(env["store"]).path(d, verify=False)
    os.chmod(p, 0o644)
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    p.write_bytes(raw)
    res = run("adapters", "verify", *S)
    assert res.exit_code == 1 and "corrupt" in res.stdout
    assert res.stderr.strip() == "error: store verification found 2 problem(s)"
    ver = runner.invoke(app, ["adapters", "verify", "--json", "--store", str(env["store"])])
    assert ver.exit_code == 1
    assert sorted(p["what"] for p in json.loads(ver.stdout)["problems"]) == ["corrupt", "dangling-ref"]
    assert_error(run("adapters", "show", "reach-v3", *S), 1, "corrupt object")
    assert p.exists()  # a read-only command quarantines nothing
    res = run("adapters", "verify", "--quarantine", *S)
    assert res.exit_code == 1 and not p.exists()
    # quarantined: now the ref dangles and verify says so
    res = run("adapters", "verify", "--json", *S)
    assert res.exit_code == 1 and [p["what"] for p in json.loads(res.stdout)["problems"]] == ["dangling-ref"]
    # re-adding repairs it
    assert run("add-adapter", env["a1"], "--task", "reach-v3", *S).exit_code == 0
    assert run("adapters", "verify", *S).exit_code == 0


_SUBPROCESS_APP = r"""
import sys
import time
sys.path.insert(0, sys.argv[1])
import typer
from policylib.cli.add import add_adapter_cmd, add_base_cmd
from policylib.cli.store import adapters_app
app = typer.Typer()
app.add_typer(adapters_app, name="adapters")
app.command("add-adapter")(add_adapter_cmd)
app.command("add-base")(add_base_cmd)
app(sys.argv[2:])
"""


def test_real_process_exit_codes(env: dict[str, Path], tmp_path: Path) -> None:
    def cli(*args: object) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-c", _SUBPROCESS_APP, str(ROOT), *map(str, args)],
            capture_output=True,
            text=True,
            timeout=120,
        )

    bad = _write(tmp_path / "bad.st", b"\x00" * 32)
    r = cli("add-base", bad, "--store", env["store"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error: ")
    assert "Traceback" not in r.stderr
    r = cli("add-adapter", env["a1"], "--task", "../../etc/passwd", "--store", env["store"])
    assert r.returncode == 2 and r.stderr.strip().startswith("error: invalid task name")
    r = cli("add-base", env["base"], "--store", env["store"], "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["kind"] == "base"
    r = cli("adapters", "list", "--store", env["store"], "--json")
    assert r.returncode == 0 and json.loads(r.stdout) == []


def test_bench_store_smoke(tmp_path: Path) -> None:
    from benchmarks.store import run_store_bench

    md = tmp_path / "benchmarks.md"
    md.write_text("# Benchmarks\n\n## Train\n\n<!-- bench:train:start -->\nkeep me\n<!-- bench:train:end -->\n")
    res = run_store_bench(md, n=3)
    for key in ("put_new", "put_existing", "get_verified", "get_validated", "sb3_load"):
        assert res[key]["p99_ms"] >= res[key]["p50_ms"] > 0
    assert res["verify"]["objects"] == 4 and isinstance(res["target_met"], bool)
    run_store_bench(md, n=2)
    text = md.read_text()
    assert "keep me" in text and text.count("<!-- bench:store:start -->") == 1 and text.count("## Store") == 1
    assert "2 iterations" in text


def test_a_missing_store_is_refused_and_not_created(env: dict[str, Path], tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    for args in (("list",), ("show", "reach-v3"), ("history", "reach-v3"), ("verify",), ("gc",), ("export", "x")):
        extra = ("--out", str(tmp_path / "x.st")) if args[0] == "export" else ()
        assert_error(run("adapters", *args, *extra, "--store", missing), 2, f"no store at {missing}")
    assert not missing.exists()
    assert run("add-base", env["base"], "--store", missing).exit_code == 0  # the adding commands create it
    assert (missing / "store.json").is_file()


def test_export_writes_the_stored_bytes(env: dict[str, Path], tmp_path: Path) -> None:
    S = ("--store", env["store"])
    run("add-base", env["base"], *S)
    a1 = _json(run("add-adapter", env["a1"], "--task", "reach-v3", *S, "--json"))["digest"]
    out = tmp_path / "out"
    out.mkdir()
    got = _json(run("adapters", "export", "reach-v3", "--out", out / "a.st", *S, "--json"))
    assert got["digest"] == a1 and got["kind"] == "adapter" and (out / "a.st").read_bytes() == env["a1"].read_bytes()
    for target in (a1, a1[7:], a1[7:19], a1[:15]):  # full, bare hex, bare prefix, sha256: prefix
        res = run("adapters", "export", target, "--out", out / "b.st", *S)
        assert res.exit_code == 0 and f"wrote adapter {a1}" in res.stdout, res.stderr
    res = run("adapters", "export", "--base", "--out", out / "base.st", *S)
    assert res.exit_code == 0 and (out / "base.st").read_bytes() == env["base"].read_bytes()
    assert_error(run("adapters", "export", "--out", out / "c.st", *S), 2, "give a task or digest to export, or --base")
    assert_error(run("adapters", "export", "reach-v3", "--base", "--out", out / "c.st", *S), 2, "is not a base")
    assert_error(run("adapters", "export", "reach-v3", "--out", tmp_path / "no" / "c.st", *S), 2, "no such directory")
    assert_error(run("adapters", "export", "nope-v3", "--out", out / "c.st", *S), 2, "unknown task 'nope-v3'")
    run("add-base", _write(tmp_path / "b2.st", h.make_base(seed=5)), *S)
    assert_error(run("adapters", "export", "--base", "--out", out / "c.st", *S), 2, "holds 2 bases")
    assert not (out / "c.st").exists()


def test_bare_hex_digests_are_digests(env: dict[str, Path]) -> None:
    S = ("--store", env["store"])
    run("add-base", env["base"], *S)
    a1 = _json(run("add-adapter", env["a1"], "--task", "reach-v3", *S, "--json"))["digest"]
    run("add-adapter", env["a2"], "--task", "reach-v3", *S)
    assert _json(run("adapters", "show", a1[7:20], *S, "--json"))["digest"] == a1
    rb = _json(run("adapters", "rollback", "reach-v3", "--to", a1[7:20], *S, "--json"))
    assert rb["digest"] == a1


def test_add_adapter_checks_the_task(env: dict[str, Path]) -> None:
    S = ("--store", env["store"])
    run("add-base", env["base"], *S)
    res = run("add-adapter", env["a1"], "--task", "push-v3", *S)
    assert_error(res, 2, f"{env['a1']} is an adapter for reach-v3, not for --task push-v3")
    assert_error(run("add-adapter", env["a1"], "--task", "rech-v3", *S), 2, "did you mean reach-v3, reach-wall-v3?")
    assert Store(env["store"]).refs() == {}
    res = run("add-adapter", env["a1"], "--task", "push-v3", "--force", *S)
    assert (
        res.exit_code == 0 and "warning: " in res.stderr and "adapter for reach-v3; using it for push-v3" in res.stderr
    )
    other = _write(env["a1"].parent / "other.st", h.make_adapter(env["base"].read_bytes(), seed=3, task="reach"))
    res = run("add-adapter", other, "--task", "reach", "--force", *S)
    assert res.exit_code == 0 and "warning: task 'reach' is not a Meta-World v3 task" in res.stderr
    assert set(Store(env["store"]).refs()) == {"push-v3", "reach"}


def test_a_closed_output_pipe_ends_quietly(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "policylib", "tasks"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=dict(os.environ, PYTHONWARNINGS="ignore"),
    )
    proc.stdout.close()  # before the command writes: its first write meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1 and err == ""


def _tree(root: Path) -> dict[str, tuple[int, int, int]]:
    """Every entry under ``root`` but the lock files: path -> (mode, size, mtime in ns)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if "locks" not in p.relative_to(root).parts:
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_mode, st.st_size, st.st_mtime_ns)
    return out


def test_read_only_commands_and_dry_runs_change_nothing(env: dict[str, Path]) -> None:
    S = ("--store", env["store"])
    assert run("add-base", env["base"], *S).exit_code == 0
    assert run("add-adapter", env["a1"], "--task", "reach-v3", *S).exit_code == 0
    stale = env["store"] / "tmp" / "obj_1_0123456789ab_elsewhere.tmp"  # a dead writer's, an hour old
    stale.write_bytes(b"partial")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    (env["store"] / "quarantine").rmdir()  # a directory an open may create
    before = _tree(env["store"])
    for cmd in (["list"], ["list", "--all"], ["show", "reach-v3"], ["history", "reach-v3"], ["verify"]):
        res = run("adapters", *cmd, *S)
        assert res.exit_code == 0, (cmd, res.stdout, res.stderr)
        assert _tree(env["store"]) == before, cmd
    res = run("adapters", "gc", "--dry-run", "--grace", "0", *S)
    assert res.exit_code == 0 and "0 temp file(s) swept" in res.stdout
    assert _tree(env["store"]) == before and stale.exists()
    res = run("adapters", "gc", *S)  # a real gc sweeps it
    assert res.exit_code == 0 and "1 temp file(s) swept" in res.stdout and not stale.exists()
