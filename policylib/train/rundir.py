"""The run directory of one training: its file names, its lock, and what state it is in.

A run directory (``--out``) holds::

    run.json                      the run record (RECORD_FILE)
    base.safetensors              a base or from-scratch run's policy (BASE_FILE)
    policy.safetensors            a full fine-tune, in the base format (POLICY_FILE)
    adapter.safetensors           a LoRA run's adapter (ADAPTER_FILE)
    adapter.actor.safetensors     its actor-only form, what robots serve (ACTOR_ADAPTER_FILE)
    checkpoints/                  full checkpoints, optimizer included (CHECKPOINT_DIR; never in git)
    resume/                       a LoRA run's light checkpoint (LIGHT_DIR; small enough for git)
    train.log                     the training's output when a sweep runs it (LOG_FILE)
    logs/                         SB3's logger output (progress.csv, TensorBoard events, ...; SB3_LOG_DIR)
    .lock                         held by the training that uses the directory (LOCK_FILE)

Every module that reads or writes these names takes them from here.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from policylib.errors import CheckpointError

RECORD_FILE = "run.json"
BASE_FILE = "base.safetensors"
POLICY_FILE = "policy.safetensors"
ADAPTER_FILE = "adapter.safetensors"
ACTOR_ADAPTER_FILE = "adapter.actor.safetensors"
CHECKPOINT_DIR = "checkpoints"
#: The file in :data:`CHECKPOINT_DIR` that names the latest complete checkpoint.
CHECKPOINT_POINTER = "latest.json"
LIGHT_DIR = "resume"
#: The file in :data:`LIGHT_DIR` written last: a light checkpoint without it is incomplete.
LIGHT_STATE = "state.json"
LOG_FILE = "train.log"
SB3_LOG_DIR = "logs"
LOCK_FILE = ".lock"
#: Run-record statuses of a run that is over (an ``"interrupted"`` run can be resumed).
FINISHED_STATUSES = ("solved", "budget_exhausted")


@dataclass(frozen=True)
class RunDir:
    """Paths and state of one run directory.

    :param path: the directory (it need not exist yet).
    """

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def record(self) -> Path:
        return self.path / RECORD_FILE

    @property
    def checkpoints(self) -> Path:
        return self.path / CHECKPOINT_DIR

    @property
    def light(self) -> Path:
        return self.path / LIGHT_DIR

    @property
    def log(self) -> Path:
        return self.path / LOG_FILE

    @property
    def lock_file(self) -> Path:
        return self.path / LOCK_FILE

    def has_full_checkpoint(self) -> bool:
        """Whether ``checkpoints/`` holds a complete checkpoint."""
        return (self.checkpoints / CHECKPOINT_POINTER).is_file()

    def has_light_checkpoint(self) -> bool:
        """Whether ``resume/`` holds a complete light checkpoint."""
        return (self.light / LIGHT_STATE).is_file()

    def is_resumable(self) -> bool:
        """Whether ``--resume`` has something to continue from (either kind of checkpoint)."""
        return self.has_full_checkpoint() or self.has_light_checkpoint()

    def clear(self) -> None:
        """Remove the run record and both kinds of checkpoint (what ``--overwrite`` replaces)."""
        import shutil

        self.record.unlink(missing_ok=True)
        for d in (self.checkpoints, self.light):
            shutil.rmtree(d, ignore_errors=True)

    def read_record(self) -> dict[str, Any] | None:
        """The run record, or ``None`` if there is none (or it is unreadable)."""
        try:
            record = json.loads(self.record.read_text())
        except (OSError, ValueError):
            return None
        return record if isinstance(record, dict) else None

    def is_finished(self) -> bool:
        """Whether the run is over: its record says ``solved`` or ``budget_exhausted``."""
        record = self.read_record()
        return record is not None and record.get("status") in FINISHED_STATUSES

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the exclusive lock of the directory (one training per directory).

        The lock file holds the pid of its holder; the lock goes with the process.

        :raises CheckpointError: another process holds it (the message names its pid).
        """
        self.path.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                raise CheckpointError(
                    f"{self.path} is in use by another training (pid {other}); wait for it or stop it first"
                ) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            yield
        finally:
            os.close(fd)  # releases the lock

    def locked_at(self) -> float | None:
        """When the lock was last taken (the lock file's modification time: taking it rewrites the
        pid), or ``None`` without a lock file. While :meth:`is_busy`, that is when the current
        training started."""
        try:
            return os.stat(self.lock_file).st_mtime
        except OSError:
            return None

    def is_busy(self) -> bool:
        """Whether a training holds the lock of the directory right now."""
        if not self.lock_file.is_file():
            return False
        fd = os.open(self.lock_file, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return False
        except BlockingIOError:
            return True
        finally:
            os.close(fd)
