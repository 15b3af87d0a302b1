"""What the server says happened is what happened: selects on a full disk, non-finite actions.

The full disk is real: a 300 KiB tmpfs mounted for the test (root only; skipped otherwise)
holds the runtime state and is filled until writes fail with ``ENOSPC``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import logging
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from service_helpers import TASKS, build_library, client_for

from adapters_store import Store
from policylib.errors import BadPolicyError, StorageError
from policylib.serve import protocol as P
from policylib.serve import zconfig
from policylib.serve.runtime import Runtime
from policylib.spec import OBS_DIM


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("failsafe-lib"))


@contextlib.contextmanager
def small_tmpfs(path: Path, size: str = "300k") -> Iterator[Path]:
    """Mount a tmpfs of ``size`` on ``path`` for the block; skip the test if mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root): {res.stderr.decode(errors='replace').strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(directory: Path) -> Path:
    """Write a file in ``directory`` until the file system is full; return it."""
    filler = directory / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError as e:
            assert e.errno == errno.ENOSPC
    return filler


def _state(path: Path) -> str:
    return json.loads(path.read_text())["active_task"]


def test_select_on_a_full_disk_changes_nothing(lib, tmp_path):
    with small_tmpfs(tmp_path / "disk") as disk:
        state = disk / "runtime" / "r.json"
        rt = Runtime(Store(lib.store_dir), state_file=state, merge=False)
        assert rt.select(TASKS[0]).persisted and _state(state) == TASKS[0]
        filler = fill(disk)
        obs = np.random.default_rng(0).normal(size=OBS_DIM).astype(np.float32)
        with pytest.raises(StorageError, match=f"cannot persist the active task '{TASKS[1]}'.*No space left") as e:
            rt.select(TASKS[1])
        assert P.code_of(e.value) == "storage_error" and f"{TASKS[0]} stays active" in str(e.value)
        assert rt.active.task == TASKS[0] and rt.act(obs, TASKS[0]).task == TASKS[0]
        assert _state(state) == TASKS[0] and sorted(p.name for p in state.parent.iterdir()) == ["r.json"]
        # best effort (what `serve --task` does at start): serves, says it is not persisted
        r = rt.select(TASKS[1], must_persist=False)
        assert not r.persisted and rt.active.task == TASKS[1] and _state(state) == TASKS[0]
        filler.unlink()
        assert rt.select(TASKS[2]).persisted and _state(state) == TASKS[2]
        assert sorted(p.name for p in state.parent.iterdir()) == ["r.json"]


def test_serve_on_a_full_disk_refuses_selects_and_keeps_serving(lib, tmp_path, caplog):
    from policylib.serve.server import PolicyServer

    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    with small_tmpfs(tmp_path / "disk") as disk:
        state = disk / "runtime" / "r.json"
        state.parent.mkdir()
        fill(disk)
        config = zconfig.server_config(listen=[endpoint])
        caplog.set_level(logging.WARNING)
        with (
            PolicyServer(lib.store_dir, robot="fd", config=config, task=TASKS[1], state_file=state, merge=False),
            client_for(endpoint, "fd") as client,
        ):
            assert client.wait_ready(timeout=60).active_task == TASKS[1]  # --task serves from memory
            assert f"cannot persist the active task '{TASKS[1]}'" in caplog.text
            assert "a restart will not restore it" in caplog.text
            events: list = []
            client.subscribe_events(events.append)
            with pytest.raises(P.RemoteStorageError, match="storage_error: cannot persist .*No space left"):
                client.select(TASKS[0])
            st = client.status()
            assert (st.active_task, st.adapter) == (TASKS[1], lib.adapters[TASKS[1]])
            assert client.act(np.zeros(OBS_DIM, np.float32), task=TASKS[1]).task == TASKS[1]
            end = time.monotonic() + 30
            while not any(e.event == "error" for e in events) and time.monotonic() < end:
                time.sleep(0.02)
        assert not state.exists() and sorted(p.name for p in disk.iterdir()) == ["filler", "runtime"]
        assert not list(state.parent.iterdir())  # no temporary file left
    err = next(e for e in events if e.event == "error")
    assert err.model_extra["code"] == "storage_error" and err.model_extra["endpoint"] == "select"


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_a_non_finite_action_is_never_returned(lib):
    from policylib.serve.actor import Actor

    rt = Runtime(Store(lib.store_dir))
    rt.select(TASKS[0])
    assert rt.settle(30)  # the fold thread has swapped in its folded copy
    entry = rt.fleet.preload(TASKS[0])
    norm = entry.meta["obs_norm"]
    obs = np.zeros(OBS_DIM, np.float32)
    good = rt.act(obs).action
    for poison in (np.nan, np.inf):
        lowrank = dict(entry.lowrank)
        name = next(iter(lowrank))
        a, b = lowrank[name]
        lowrank[name] = (a, b * np.float32(poison))  # values that no validated adapter can hold
        bad = Actor(rt.fleet.base_actor, entry.mean, entry.var, norm["clip"], norm["epsilon"], rt.fleet.low, rt.fleet.high, lowrank=lowrank)  # fmt: skip
        rt.apply_fold({rt.active.digest: dataclasses.replace(rt.active, actor=bad)})  # a folded copy gone wrong
        assert rt.active.actor is bad
        with pytest.raises(BadPolicyError, match=f"the policy of {TASKS[0]} .* computed a non-finite action"):
            rt.act(obs)
    rt.select(TASKS[0])
    assert rt.settle(30) and np.array_equal(rt.act(obs).action, good)
    rt.close()


def _remount(path: Path, mode: str) -> None:
    res = subprocess.run(["mount", "-o", f"remount,{mode}", str(path)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot remount the tmpfs {mode}: {res.stderr.decode(errors='replace').strip()}")


def test_a_push_on_a_full_or_read_only_disk_replies_storage_error(lib, tmp_path):
    """ENOSPC and EROFS on the store's write path (adapters/add) reply storage_error, never internal."""
    import shutil

    from service_helpers import EXTRA_TASK

    from policylib.serve.server import PolicyServer

    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    with small_tmpfs(tmp_path / "disk", size="16m") as disk:
        shutil.copytree(lib.store_dir, disk / "store")
        config = zconfig.server_config(listen=[endpoint])
        with (
            PolicyServer(disk / "store", robot="fp", config=config, task=TASKS[0], merge=False) as server,
            client_for(endpoint, "fp") as client,
        ):
            client.wait_ready(timeout=60)
            filler = fill(disk)
            with pytest.raises(P.RemoteStorageError, match="storage_error: .*No space left on device"):
                client.add_adapter(EXTRA_TASK, lib.extra_bundle)
            filler.unlink()
            _remount(disk, "ro")
            try:
                with pytest.raises(P.RemoteStorageError, match="storage_error: .*Read-only file system"):
                    client.add_adapter(EXTRA_TASK, lib.extra_bundle)
            finally:
                _remount(disk, "rw")
            st = client.status()
            assert EXTRA_TASK not in st.tasks and st.active_task == TASKS[0]
            assert set(st.errors_by_code) == {"storage_error"}
            assert client.add_adapter(EXTRA_TASK, lib.extra_bundle).task == EXTRA_TASK  # room again: it lands
            assert server.store.ref(EXTRA_TASK) is not None
        assert not list((disk / "store" / "tmp").iterdir())  # nothing partial left
