"""Crash safety: a writer killed with SIGKILL at any point leaves no object or a complete one.

A forked writer loops over puts (and ref updates) of a ~2.7 MB base object with
varying content; the parent sleeps a random short time and SIGKILLs it.  Then:
the store holds only complete, verified objects; refs name only complete
objects; opening the store sweeps the dead writer's temp files.  A few trials
use a real ``python`` subprocess instead of a fork, and deterministic
tests kill the writer at chosen points (mid-write, after the rename, between the history
line and the ref update of a set, a rollback and a remove).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import store_helpers as h

from adapters_store import ObjectNotFound, Store, StoreError, formats

ROOT = Path(__file__).resolve().parents[1]
FORK = mp.get_context("fork")
TEMPLATE = h.make_paper_base()  # ~2.7 MB
_T, _M, _DATA_OFF = formats.read_header(TEMPLATE)
LOG_STD_OFF = _DATA_OFF + _T["log_std"].offsets[0]
N_FORK_TRIALS = 50
N_EXEC_TRIALS = 4


def _log_std(seed: int, i: int) -> float:
    """A distinct in-bounds log_std value for write ``i`` of writer ``seed`` (|log_std| <= 5)."""
    return ((seed * 1000 + i) % 10_000) * 1e-3 - 5.0


def _variant(buf: bytearray, value: float) -> bytes:
    struct.pack_into("<f", buf, LOG_STD_OFF, value)
    return bytes(buf)


def _writer_loop(root: str, seed: int, ready) -> None:  # runs in the child until killed
    s = Store(root)
    buf = bytearray(TEMPLATE)
    ready.set()
    i = 0
    while True:
        d = s.put(_variant(buf, _log_std(seed, i)), kind="base")
        if i % 2 == 1:
            s.set_ref("crash", d)
        i += 1


def _check_store_after_crash(root: Path) -> tuple[int, int]:
    """Assert the crash invariants; return (temp files left by the writer, objects)."""
    leftovers = len(list((root / "tmp").iterdir()))
    s = Store(root)  # opening sweeps the dead writer's temp files
    assert list((root / "tmp").iterdir()) == [], "temp files of a dead writer were not swept"
    objs = s.objects()
    for d in objs:
        data = s.get(d)  # verified size + digest
        formats.validate_base(data)
    for task, d in s.refs().items():
        assert s.has(d), f"ref {task} names missing object {d}"
        s.get(d)
        hist = s.history(task)
        assert hist and hist[-1]["digest"] == d, "the history's last change is not the ref"
    # a kill between the history write and the ref update leaves one line that never took
    # effect: reported, and ignored by history and rollback
    problems = [p for p in s.verify() if p.what != "unconfirmed-history"]
    assert problems == [], problems
    assert list((root / "quarantine").iterdir()) == []
    return leftovers, len(objs)


def test_sigkill_writer_at_random_points(tmp_path: Path) -> None:
    seed = int.from_bytes(os.urandom(4), "little")
    rng = random.Random(seed)
    hit_mid_write = 0
    total_objects = 0
    for trial in range(N_FORK_TRIALS):
        root = tmp_path / f"t{trial}"
        Store(root)
        ready = FORK.Event()
        p = FORK.Process(target=_writer_loop, args=(str(root), trial, ready), daemon=True)
        p.start()
        assert ready.wait(30), "writer did not start"
        time.sleep(rng.uniform(0.0, 0.12))
        os.kill(p.pid, signal.SIGKILL)
        p.join(30)
        assert p.exitcode == -signal.SIGKILL
        try:
            left, n = _check_store_after_crash(root)
        except AssertionError as e:  # pragma: no cover - keep the seed for reproduction
            raise AssertionError(f"trial {trial} (seed {seed}): {e}") from None
        hit_mid_write += left > 0
        total_objects += n
        if trial % 5:  # keep disk use small
            _rmtree(root)
    # informational (not asserted, the timing is random): how often the kill landed mid-write
    print(f"\n{N_FORK_TRIALS} kills: {hit_mid_write} left a temp file, {total_objects} complete objects")


def _rmtree(root: Path) -> None:
    import shutil

    shutil.rmtree(root, ignore_errors=True)


_EXEC_WRITER = r"""
import struct, sys
sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[1] + "/tests")
import store_helpers as h
from adapters_store import Store, formats
root, seed = sys.argv[2], int(sys.argv[3])
data = bytearray(h.make_paper_base())
t, _m, off = formats.read_header(bytes(data))
off += t["log_std"].offsets[0]
s = Store(root)
print("ready", flush=True)
i = 0
while True:
    struct.pack_into("<f", data, off, ((seed * 1000 + i) % 10_000) * 1e-3 - 5.0)
    d = s.put(bytes(data), kind="base")
    if i % 2:
        s.set_ref("crash", d)
    i += 1
"""


def test_sigkill_exec_subprocess_writer(tmp_path: Path) -> None:
    rng = random.Random()
    for trial in range(N_EXEC_TRIALS):
        root = tmp_path / f"x{trial}"
        proc = subprocess.Popen(
            [sys.executable, "-c", _EXEC_WRITER, str(ROOT), str(root), str(trial)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            line = proc.stdout.readline()
            assert line.strip() == "ready", proc.stderr.read()
            time.sleep(rng.uniform(0.02, 0.25))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
            proc.stdout.close()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        _check_store_after_crash(root)


# ---------------------------------------------------------------------------- deterministic kill points


def _hang(signal_path: str) -> None:
    Path(signal_path).write_text("here")
    while True:
        time.sleep(10)


def _child_mid_write(root: str, sig: str) -> None:
    s = Store(root)
    real_write = os.write

    def partial_write(fd, data):  # write half of the object, then "hang" until killed
        if len(data) > 1_000_000:
            real_write(fd, bytes(data[: len(data) // 2]))
            _hang(sig)
        return real_write(fd, data)

    os.write = partial_write  # (child only)
    s.put(TEMPLATE)


def _child_after_rename(root: str, sig: str) -> None:
    s = Store(root)
    real_rename = os.rename

    def rename_then_hang(a, b):
        real_rename(a, b)
        if "/objects/" in str(b):
            _hang(sig)

    os.rename = rename_then_hang
    s.put(TEMPLATE)


def _child_mid_ref_change(root: str, op: str, digest: str, sig: str) -> None:
    """Run ``op`` on task "crash" and hang (lock held) right after its history line is written."""
    s = Store(root)
    real_replace, real_unlink = os.replace, os.unlink

    def replace_hang(a, b):
        if "/refs/tasks/" in str(b):
            _hang(sig)  # history line written, ref not yet replaced
        return real_replace(a, b)

    def unlink_hang(p, *a, **kw):
        if "/refs/tasks/" in str(p):
            _hang(sig)  # "remove" line written, ref not yet removed
        return real_unlink(p, *a, **kw)

    os.replace, os.unlink = replace_hang, unlink_hang
    if op == "set":
        s.set_ref("crash", digest)
    elif op == "rollback":
        s.rollback("crash")
    else:
        s.remove_ref("crash")


def _run_until_hang(target, args: tuple, sig: Path) -> None:
    p = FORK.Process(target=target, args=args, daemon=True)
    p.start()
    deadline = time.monotonic() + 60
    while not sig.exists():
        assert p.is_alive(), "child exited before reaching the kill point"
        assert time.monotonic() < deadline, "child did not reach the kill point"
        time.sleep(0.01)
    os.kill(p.pid, signal.SIGKILL)
    p.join(30)
    assert p.exitcode == -signal.SIGKILL


def test_kill_mid_write_leaves_no_object(tmp_path: Path) -> None:
    root = tmp_path / "s"
    Store(root)
    _run_until_hang(_child_mid_write, (str(root), str(tmp_path / "sig")), tmp_path / "sig")
    tmps = list((root / "tmp").iterdir())
    assert len(tmps) == 1 and 0 < tmps[0].stat().st_size < len(TEMPLATE)
    left, n = _check_store_after_crash(root)
    assert (left, n) == (1, 0)


def test_kill_after_rename_leaves_complete_object(tmp_path: Path) -> None:
    root = tmp_path / "s"
    Store(root)
    _run_until_hang(_child_after_rename, (str(root), str(tmp_path / "sig")), tmp_path / "sig")
    _left, n = _check_store_after_crash(root)
    assert n == 1 and Store(root).get(h.digest_of(TEMPLATE)) == TEMPLATE


def _kill_mid(tmp_path: Path, op: str, digest: str = "") -> Store:
    sig = tmp_path / "sig"
    _run_until_hang(_child_mid_ref_change, (str(tmp_path / "s"), op, digest, str(sig)), sig)
    sig.unlink()
    return Store(tmp_path / "s", lock_timeout=10)  # the dead writer's lock is free again


def _unconfirmed(s: Store) -> list[str]:
    return [p.where for p in s.verify_report().warnings if p.what == "unconfirmed-history"]


def test_kill_mid_ref_update_keeps_refs_consistent(tmp_path: Path) -> None:
    s = Store(tmp_path / "s")
    d1 = s.put(TEMPLATE)
    s.set_ref("crash", d1)
    d2 = s.put(_variant(bytearray(TEMPLATE), 4.2))
    s = _kill_mid(tmp_path, "set", d2)
    hist_file = s.root / "refs" / "history" / "crash.jsonl"
    assert s.ref("crash") == d1  # old ref, intact
    assert len(hist_file.read_text().splitlines()) == 2  # the line was written...
    assert [e["digest"] for e in s.history("crash")] == [d1]  # ...but does not count
    with pytest.raises(StoreError, match="no earlier version"):
        s.rollback("crash")  # never "back" to d2, which the task never had
    with pytest.raises(ObjectNotFound, match="not in the history"):
        s.rollback("crash", to=d2)
    assert _unconfirmed(s) == ["refs/history/crash.jsonl:2"]
    _check_store_after_crash(tmp_path / "s")
    s.set_ref("crash", d2)  # the lock can be taken; the residue line is dropped first
    assert s.ref("crash") == d2 and len(hist_file.read_text().splitlines()) == 2
    assert [e["digest"] for e in s.history("crash")] == [d1, d2] and s.verify() == []
    assert s.rollback("crash") == d1


def test_kill_mid_rollback_and_mid_remove(tmp_path: Path) -> None:
    s = Store(tmp_path / "s")
    d1 = s.put(TEMPLATE)
    d2 = s.put(_variant(bytearray(TEMPLATE), 4.2))
    s.set_ref("crash", d1)
    s.set_ref("crash", d2)
    s = _kill_mid(tmp_path, "rollback")
    assert s.ref("crash") == d2 and [e["action"] for e in s.history("crash")] == ["set", "set"]
    assert _unconfirmed(s) == ["refs/history/crash.jsonl:3"]
    s = _kill_mid(tmp_path, "remove")  # the rollback residue is dropped, then the remove line hangs
    assert s.ref("crash") == d2 and [e["digest"] for e in s.history("crash")] == [d1, d2]
    assert _unconfirmed(s) == ["refs/history/crash.jsonl:3"]
    assert s.rollback("crash") == d1  # the undo skips the remove that never happened
    assert [e["action"] for e in s.history("crash")] == ["set", "set", "rollback"] and s.verify() == []
    assert s.remove_ref("crash") == d1 and s.ref("crash") is None
    assert s.rollback("crash") == d1 and s.verify() == []


def test_unconfirmed_history_is_a_warning_and_verify_repair_settles_it(tmp_path: Path) -> None:
    s = Store(tmp_path / "s")
    d1 = s.put(TEMPLATE)
    s.set_ref("crash", d1)
    d2 = s.put(_variant(bytearray(TEMPLATE), 4.2))
    s = _kill_mid(tmp_path, "set", d2)  # a kill between the history line and the ref update
    hist_file = s.root / "refs" / "history" / "crash.jsonl"
    assert len(hist_file.read_text().splitlines()) == 2 and s.verify() == []
    cli = [sys.executable, "-m", "policylib", "adapters", "verify", "--store", str(s.root)]
    for _ in range(2):  # a health check that runs verify does not alarm, and verify changes nothing
        res = subprocess.run(cli, capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert res.returncode == 0, res.stderr
        assert "warning: unconfirmed-history: refs/history/crash.jsonl:2:" in res.stdout
        assert res.stdout.strip().endswith("0 problem(s), 1 warning(s)")
        assert len(hist_file.read_text().splitlines()) == 2
    res = subprocess.run([*cli, "--repair"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "repaired: dropped 1 unconfirmed history line(s) of task crash" in res.stdout
    assert res.stdout.strip().endswith("0 problem(s), 0 warning(s)")
    assert len(hist_file.read_text().splitlines()) == 1 and _unconfirmed(s) == []
    assert s.ref("crash") == d1 and [e["digest"] for e in s.history("crash")] == [d1]
    assert s.repair_history() == {}  # settled: nothing left to drop
    s.set_ref("crash", d2)
    assert [e["digest"] for e in s.history("crash")] == [d1, d2] and s.rollback("crash") == d1
