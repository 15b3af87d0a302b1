"""What a library knows about each policy: its mark against the success bar.

A policy's mark comes from its held-out evaluations (``policylib library evaluate``: seeds
no training used), never from the early-stopping evaluation of training, which is the
first evaluation to reach the bar and so selected for being high. The held-out sets of an
entry (``heldout``, and ``heldout_second`` from a second, independent seed range) are
pooled, and the 95% Wilson interval of the pooled success rate decides:

- **at bar**: the interval's lower bound is at or above the bar;
- **below bar**: its upper bound is below the bar;
- **undecided**: the interval contains the bar;
- **not measured**: no held-out evaluation yet.

``reached_bar`` in ``library.json`` is ``false`` exactly when the policy is below the bar
(``null`` when not measured), and ``bar_verdict`` holds the verdict itself. Selecting a
policy below the bar still works; the server, ``policylib library list`` and
``policylib adapters show`` name its figure in a warning. Torch-free and zenoh-free: the
server imports this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from policylib.errors import AdapterError
from policylib.library import LIBRARY_DIR, read_listing
from policylib.spec import SUCCESS_THRESHOLD
from policylib.stats import wilson_interval

AT_BAR, BELOW_BAR, UNDECIDED, NOT_MEASURED = "at bar", "below bar", "undecided", "not measured"
#: The keys of an entry's held-out sets: the first range, and a second independent one.
HELDOUT_KEYS: tuple[str, ...] = ("heldout", "heldout_second")


@dataclass(frozen=True)
class Mark:
    """A policy's standing against the bar, from its pooled held-out episodes.

    :param verdict: :data:`AT_BAR`, :data:`BELOW_BAR`, :data:`UNDECIDED` or :data:`NOT_MEASURED`.
    :param successes: pooled held-out successes (0 when not measured).
    :param episodes: pooled held-out episodes (0 when not measured).
    :param bar: the success bar.
    :param sets: how many held-out sets were pooled.
    """

    verdict: str
    successes: int
    episodes: int
    bar: float
    sets: int

    @property
    def interval(self) -> tuple[float, float]:
        """95% Wilson interval of the pooled held-out success rate (``(0, 1)`` when not measured)."""
        return wilson_interval(self.successes, self.episodes)

    @property
    def reached_bar(self) -> bool | None:
        """``False`` below the bar, ``None`` when not measured, else ``True``."""
        return None if self.verdict == NOT_MEASURED else self.verdict != BELOW_BAR

    def figure(self) -> str:
        """``held-out 186/200 = 93.0% [88.6%, 95.8%]`` (``pooled over 2 sets`` when more than one)."""
        if not self.episodes:
            return "held-out not measured"
        lo, hi = self.interval
        pooled = f", pooled over {self.sets} seed ranges" if self.sets > 1 else ""
        return (
            f"held-out {self.successes}/{self.episodes} = {self.successes / self.episodes:.1%} "
            f"[{lo:.1%}, {hi:.1%}]{pooled}"
        )

    def text(self) -> str:
        """``below the 98% bar: held-out 186/200 = 93.0% [88.6%, 95.8%]``."""
        what = {AT_BAR: "at the", BELOW_BAR: "below the", UNDECIDED: "undecided against the"}.get(self.verdict)
        if what is None:
            return f"not measured against the {self.bar:.0%} bar (no held-out evaluation)"
        return f"{what} {self.bar:.0%} bar: {self.figure()}"


def mark_of(entry: dict[str, Any], bar: float = SUCCESS_THRESHOLD) -> Mark:
    """The mark of one listing entry (a task's or the base's) from its held-out sets.

    :param entry: the entry (``heldout`` / ``heldout_second``: ``{successes, episodes, ...}``).
    :param bar: the success bar (the listing's ``success_bar``).
    :return: the :class:`Mark`.
    """
    sets = [entry[k] for k in HELDOUT_KEYS if isinstance(entry.get(k), dict) and entry[k].get("episodes")]
    k = sum(int(s["successes"]) for s in sets)
    n = sum(int(s["episodes"]) for s in sets)
    if not n:
        return Mark(NOT_MEASURED, 0, 0, bar, 0)
    lo, hi = wilson_interval(k, n)
    verdict = AT_BAR if lo >= bar else BELOW_BAR if hi < bar else UNDECIDED
    return Mark(verdict, k, n, bar, len(sets))


def apply_mark(entry: dict[str, Any], bar: float = SUCCESS_THRESHOLD) -> Mark:
    """Write an entry's mark into it: ``reached_bar``, ``bar_verdict`` and ``bar_basis``.

    :param entry: a listing entry (changed in place).
    :param bar: the success bar.
    :return: the mark written.
    """
    m = mark_of(entry, bar)
    entry["reached_bar"] = m.reached_bar
    entry["bar_verdict"] = m.verdict
    entry["bar_basis"] = (
        f"95% Wilson interval of the held-out success ({m.figure().removeprefix('held-out ')}) against the "
        f"{bar:.0%} bar: at bar if the lower bound >= the bar, below bar if the upper bound < the bar"
        if m.episodes
        else "no held-out evaluation yet (policylib library evaluate)"
    )
    return m


def adapter_marks(library: Path = LIBRARY_DIR) -> dict[str, tuple[str, Mark]]:
    """The mark of every adapter a library lists, by digest.

    :param library: library directory (default: the shipped one).
    :return: ``{adapter digest: (task, mark)}``; empty when there is no readable listing.
    """
    try:
        listing = read_listing(library)
    except AdapterError:  # a missing or unreadable listing marks nothing
        return {}
    bar = float(listing.get("success_bar", SUCCESS_THRESHOLD))
    return {
        str(entry["adapter"]): (task, mark_of(entry, bar))
        for task, entry in (listing.get("tasks") or {}).items()
        if isinstance(entry, dict) and entry.get("adapter")
    }


def below_bar_adapters(library: Path = LIBRARY_DIR) -> dict[str, tuple[str, Mark]]:
    """The adapters a library marks below its bar, by digest (see :func:`adapter_marks`)."""
    return {d: (t, m) for d, (t, m) in adapter_marks(library).items() if m.verdict == BELOW_BAR}


def adapter_mark_json(digest: str) -> dict[str, Any] | None:
    """The shipped library's mark of an adapter as JSON (``None`` if the library does not list it)."""
    found = adapter_marks().get(digest)
    if found is None:
        return None
    task, m = found
    facts = {k: getattr(m, k) for k in ("verdict", "successes", "episodes", "bar")}
    return {"task": task, **facts, "wilson95": list(m.interval), "text": f"{task}: {m.text()}"}
