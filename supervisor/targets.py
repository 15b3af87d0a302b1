"""What a ``select`` names: a task, a full adapter digest, or an unambiguous digest prefix.

``policylib-supervisor select X`` accepts

- a task name (``drawer-open-v3``), sent as it is;
- a full digest, ``sha256:<64 hex>`` or the 64 hex digits alone, sent as ``sha256:<64 hex>``;
- a digest prefix of at least :data:`MIN_PREFIX` hex digits, with or without ``sha256:``,
  resolved to the full digest before anything is sent, against the adapter digests the
  robot's ``status`` lists (its active adapter and, where the server lists them, every
  task's adapter). A prefix that matches none, or more than one, is refused: it is never
  sent as a literal task name.

A bare hex string that is one of the robot's task names is that task.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping

from adapters_store.names import DIGEST_PREFIX, MIN_PREFIX_HEX, digest_prefix
from policylib.errors import ConfigError

__all__ = ["MIN_PREFIX", "ACCEPTED_FORMS", "looks_like_digest", "known_digests", "resolve_target", "suggest_tasks"]

#: Fewest hex digits of a digest prefix (the store's rule: :data:`adapters_store.names.MIN_PREFIX_HEX`).
MIN_PREFIX = MIN_PREFIX_HEX
#: The forms a select target may take, for messages.
ACCEPTED_FORMS = (
    f"a task name, a digest (sha256:<64 hex>), or an unambiguous digest prefix of at least {MIN_PREFIX} hex digits "
    "(with or without sha256:)"
)
_PREFIX = DIGEST_PREFIX


def looks_like_digest(target: str) -> bool:
    """Whether ``target`` is meant as a digest: it starts with ``sha256:`` or is hex digits only."""
    return target.strip().lower().startswith(_PREFIX) or digest_prefix(target) is not None


def known_digests(status: object) -> tuple[dict[str, list[str]], bool]:
    """The adapter digests a ``status`` reply names, with the tasks that point at each.

    :param status: a :class:`~policylib.serve.protocol.StatusReply` (or any object with its fields).
    :return: ``({digest: [tasks]}, complete)``: ``complete`` when the reply lists every task's
        adapter (an ``adapters`` mapping task -> digest), not only the active one.
    """
    found: dict[str, list[str]] = {}
    listing = getattr(status, "adapters", None)
    complete = isinstance(listing, Mapping)
    if complete:
        for task, digest in listing.items():
            found.setdefault(str(digest), []).append(str(task))
    active = getattr(status, "adapter", None)
    if isinstance(active, str):
        tasks = found.setdefault(active, [])
        task = getattr(status, "active_task", None)
        if isinstance(task, str) and not task.startswith(_PREFIX) and task not in tasks:
            tasks.append(task)
    return found, complete


def resolve_target(target: str, status: object, robot: str = "the robot") -> str:
    """The select payload for ``target``: a task name as given, a digest as the full digest.

    :param target: what the user typed (see the module docstring).
    :param status: the robot's ``status`` reply (its ``tasks``, ``adapter`` and, where
        offered, ``adapters``).
    :param robot: the robot's id, for messages.
    :raises ConfigError: not a valid digest or prefix, a prefix that matches no or several
        of the robot's adapters, or a prefix the robot's status cannot resolve (the message
        names the accepted forms).
    :return: a task name or ``sha256:<64 hex>``.
    """
    t = target.strip()
    tasks = list(getattr(status, "tasks", []) or [])
    if t in tasks or not looks_like_digest(t):
        return t
    hexpart = digest_prefix(t)
    if hexpart is None:
        raise ConfigError(f"{target!r} is not a digest or digest prefix; a select takes {ACCEPTED_FORMS}")
    if len(hexpart) == 64:
        return _PREFIX + hexpart
    found, complete = known_digests(status)
    matches = sorted(d for d in found if d.removeprefix(_PREFIX).startswith(hexpart))
    if len(matches) > 1:
        raise ConfigError(f"digest prefix {target!r} is ambiguous on {robot}: it matches {', '.join(matches)}")
    if not complete:
        raise ConfigError(
            f"cannot resolve the digest prefix {target!r}: the status of {robot} does not list its adapters' "
            f"digests; give the full digest (sha256:<64 hex>) or a task name"
        )
    if not matches:
        raise ConfigError(f"no adapter of {robot} has a digest starting with {target!r}")
    return matches[0]


def suggest_tasks(task: str, tasks: Iterable[str]) -> str:
    """``"; did you mean a, b?"`` for the robot's task names closest to ``task`` (or ``""``)."""
    close = difflib.get_close_matches(task, list(tasks), n=3, cutoff=0.6)
    return f"; did you mean {', '.join(close)}?" if close else ""
