"""Task families: which task names a base serves, and what its observations and actions are.

A base belongs to one **task family**. Meta-World v3 is the reference family (its 50 task
names, :data:`~policylib.spec.METAWORLD_V3_TASKS`); any other family declares its task names
in its base's metadata (``"family": {"name": ..., "tasks": [...]}``), written by
``policylib import-base --family FILE``. A family with no task list accepts any valid task name.

:class:`BaseSpec` reads what the serving side needs from a base's metadata: the observation and
action spaces (shape, bounds, dtype) and the family. A base written before families existed has
neither key, and reads as a Meta-World base (39 observations, actions in ``[-1, 1]^4``).

Standard library only (no NumPy; task names are checked by :mod:`adapters_store.names`): every layer may use it.
"""

from __future__ import annotations

import difflib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from policylib.errors import ConfigError, UnknownTaskError
from policylib.spec import ACT_DIM, METAWORLD_V3_TASKS, OBS_DIM

__all__ = ["METAWORLD_V3", "OPEN", "BaseSpec", "Box", "TaskFamily", "family_of", "read_family"]


@dataclass(frozen=True)
class TaskFamily:
    """A family of tasks served by one base.

    :param name: the family's name (``metaworld-v3``, ``pendulum-gravity``, ...).
    :param tasks: its task names; empty: any valid task name.
    :param description: one line for people.
    """

    name: str
    tasks: tuple[str, ...] = ()
    description: str = ""

    def knows(self, task: str) -> bool:
        """Whether ``task`` is one of the family's tasks (always, for a family without a list)."""
        return not self.tasks or task in self.tasks

    def closest(self, task: str, n: int = 3) -> list[str]:
        """The family's task names closest to ``task`` (for "did you mean ...?"), best first."""
        return difflib.get_close_matches(task, self.tasks, n=n, cutoff=0.6)

    def unknown_message(self, task: str) -> str:
        """``unknown task 'x': not a <family> task; did you mean a, b?`` (never the whole list of a long family)."""
        close = self.closest(task)
        if close:
            hint = f"did you mean {', '.join(close)}?"
        elif self.name == METAWORLD_V3.name:
            hint = "`policylib tasks` lists the valid names"
        else:
            hint = f"its tasks: {', '.join(self.tasks[:12])}{', ...' if len(self.tasks) > 12 else ''}"
        return f"unknown task {task!r}: not a {self.label} task; {hint}"

    @property
    def label(self) -> str:
        """How messages name the family (``Meta-World v3`` for the reference family)."""
        return "Meta-World v3" if self.name == METAWORLD_V3.name else self.name

    def check(self, task: str) -> str:
        """Return ``task`` if the family knows it.

        :raises UnknownTaskError: with the closest names.
        """
        if not self.knows(task):
            raise UnknownTaskError(self.unknown_message(task))
        return task

    def to_meta(self) -> dict[str, Any]:
        """The ``family`` entry of a base's metadata."""
        out: dict[str, Any] = {"name": self.name, "tasks": list(self.tasks)}
        if self.description:
            out["description"] = self.description
        return out

    @classmethod
    def from_meta(cls, d: Mapping[str, Any]) -> TaskFamily:
        """Inverse of :meth:`to_meta` (the store validated the entry)."""
        return cls(str(d["name"]), tuple(str(t) for t in d.get("tasks") or ()), str(d.get("description") or ""))


#: The reference family: Meta-World v3's 50 tasks.
METAWORLD_V3 = TaskFamily("metaworld-v3", METAWORLD_V3_TASKS, "Meta-World v3 (MT1), Sawyer arm")
#: The family of a base on other spaces that declares none: any valid task name.
OPEN = TaskFamily("open", (), "a base that declares no task family: any task name")


def family_of(base_meta: Mapping[str, Any]) -> TaskFamily:
    """The task family of a base: the one it declares; without one, Meta-World v3 for a base on
    Meta-World's spaces (every base written before families existed) and :data:`OPEN` otherwise.

    :param base_meta: a (validated) base metadata object.
    """
    d = base_meta.get("family")
    if d:
        return TaskFamily.from_meta(d)
    if int(base_meta.get("obs_dim", OBS_DIM)) == OBS_DIM and int(base_meta.get("act_dim", ACT_DIM)) == ACT_DIM:
        return METAWORLD_V3
    return OPEN


def read_family(path: Path | str) -> TaskFamily:
    """Read a family file: ``{"name": "...", "tasks": ["...", ...], "description": "..."}``.

    :raises ConfigError: unreadable, or not such an object.
    """
    from adapters_store.names import validate_task_name

    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"cannot read family file {p}: {e}") from None
    if not isinstance(d, dict) or not isinstance(d.get("name"), str) or not d["name"]:
        raise ConfigError(f"family file {p}: expected an object with a non-empty 'name'")
    tasks = d.get("tasks", [])
    if not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
        raise ConfigError(f"family file {p}: 'tasks' must be a list of task names")
    try:
        for t in tasks:
            validate_task_name(t)
    except ValueError as e:
        raise ConfigError(f"family file {p}: {e}") from None
    return TaskFamily(d["name"], tuple(tasks), str(d.get("description", "")))


@dataclass(frozen=True)
class Box:
    """A flat Box space: its size, bounds (``None`` for an unbounded side) and dtype."""

    dim: int
    low: tuple[float | None, ...]
    high: tuple[float | None, ...]
    dtype: str = "float32"

    def hold(self) -> tuple[float, ...]:
        """The hold action of this space: zero, moved into the bounds where zero lies outside them."""
        out = []
        for lo, hi in zip(self.low, self.high, strict=True):
            x = 0.0
            if lo is not None and x < lo:
                x = lo
            if hi is not None and x > hi:
                x = hi
            out.append(x)
        return tuple(out)


def _box(d: Mapping[str, Any] | None, dim: int, default: float | None) -> Box:
    if not d:
        return Box(dim, (None if default is None else -default,) * dim, (default,) * dim)
    low = tuple(None if v is None else float(v) for v in d.get("low") or [None] * dim)
    high = tuple(None if v is None else float(v) for v in d.get("high") or [None] * dim)
    return Box(dim, low, high, str(d.get("dtype", "float32")))


@dataclass(frozen=True)
class BaseSpec:
    """What the serving side needs to know of a base: its spaces and its task family."""

    observation: Box
    action: Box
    family: TaskFamily

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> BaseSpec:
        """Read a (validated) base metadata object; a base without the keys reads as Meta-World's."""
        obs_dim, act_dim = int(meta.get("obs_dim", OBS_DIM)), int(meta.get("act_dim", ACT_DIM))
        return cls(
            _box(meta.get("observation_space"), obs_dim, None),
            _box(meta.get("action_space"), act_dim, 1.0),
            family_of(meta),
        )

    def status_fields(self) -> dict[str, Any]:
        """The ``status`` reply's fields of the base: ``family``, ``obs_dim``, ``act_dim``, ``action_low``, ``action_high``."""
        return {
            "family": self.family.name,
            "obs_dim": self.observation.dim,
            "act_dim": self.action.dim,
            "action_low": list(self.action.low),
            "action_high": list(self.action.high),
        }


def space_meta(low: Any, high: Any, dtype: str = "float32") -> dict[str, Any]:
    """The ``observation_space`` / ``action_space`` entry of a base's metadata (infinite bounds as ``null``)."""
    lo = [float(x) for x in low]
    hi = [float(x) for x in high]
    return {
        "shape": [len(lo)],
        "low": [x if math.isfinite(x) else None for x in lo],
        "high": [x if math.isfinite(x) else None for x in hi],
        "dtype": dtype,
    }
