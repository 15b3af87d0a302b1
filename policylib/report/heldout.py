"""Held-out evaluation of a policy library: every shipped policy on seeds no training used.

``policylib library evaluate`` runs it and records the outcome in ``library.json`` next to
the early-stopping figure, as ``heldout: {episodes, successes, success, wilson95, seeds,
policylib_version}``.

Seeds
    A training run of seed ``s`` steps envs seeded ``s`` to ``s + n_envs - 1`` and runs all
    its evaluations (early stopping and the final one) on ``10_000 + s``
    (:attr:`policylib.train.config.TrainConfig.resolved_eval_seed`, recorded as ``eval_seed``
    in ``run.json``); ``policylib eval`` and the demo default to seed 1000. The held-out
    evaluation uses the seeds from :data:`HELDOUT_SEED` (20,000) on, which none of these
    reach for run seeds below 10,000. A second, independent range starts at
    :data:`HELDOUT_SECOND_SEED` (30,000; ``policylib library evaluate --second``) and is
    recorded as ``heldout_second``; the two ranges may not overlap. The library's mark of a
    policy pools both (:mod:`policylib.library.marks`).

Goals
    A Meta-World MT1 env draws its 50 goals from its seed, and an evaluation env visits
    each of them once per 50 resets. With deterministic actions an episode on a goal
    repeats exactly, so a second pass over the same 50 goals repeats the outcomes of the
    first and adds no information. The held-out evaluation therefore runs
    :data:`~policylib.spec.EVAL_EPISODES` episodes per seed on consecutive seeds: 200
    episodes are 4 seeds x 50 goals, 200 distinct goals, every goal of each seed once.

Actor and success rule
    An adapter is evaluated with the actor the server builds
    (:meth:`policylib.serve.runtime.Runtime.prepare`: the NumPy
    :class:`~policylib.serve.actor.Actor`, LoRA merged); the base with the same actor over
    its own weights and normalization statistics. Actions are deterministic, and an episode
    succeeds if ``info["success"]`` is 1 at any step (:func:`policylib.train.evaluate.evaluate`,
    the rule of training).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from adapters_store.fsio import atomic_write_text
from policylib import __version__
from policylib.errors import ConfigError, UnknownTaskError
from policylib.library import LIBRARY_DIR, listing_path, open_library, read_listing
from policylib.library.marks import HELDOUT_KEYS, apply_mark
from policylib.spec import EVAL_EPISODES, SUCCESS_THRESHOLD
from policylib.stats import wilson_interval

logger = logging.getLogger(__name__)

#: First seed of the held-out evaluation envs (pass ``k`` uses ``HELDOUT_SEED + k``).
HELDOUT_SEED = 20_000
#: First seed of the second, independent held-out range (recorded as ``heldout_second``).
HELDOUT_SECOND_SEED = 30_000
#: Episodes of a held-out evaluation: 4 seeds x the 50 goals of each.
HELDOUT_EPISODES = 4 * EVAL_EPISODES
#: Key of the base in the result of :func:`evaluate_library` (tasks are keyed by name).
BASE = "base"


def heldout_passes(episodes: int, first_seed: int = HELDOUT_SEED) -> list[tuple[int, int]]:
    """The evaluation envs of a held-out evaluation: ``(seed, episodes)`` per pass.

    Every pass but possibly the last runs :data:`~policylib.spec.EVAL_EPISODES` episodes,
    one per goal of its seed.

    :param episodes: episodes in all (at least 1).
    :param first_seed: seed of the first pass.
    :raises ConfigError: ``episodes`` below 1.
    :return: ``[(first_seed, 50), (first_seed + 1, 50), ..., (last seed, rest)]``.
    """
    if episodes < 1:
        raise ConfigError(f"a held-out evaluation needs at least 1 episode, got {episodes}")
    full, rest = divmod(episodes, EVAL_EPISODES)
    passes = [(first_seed + k, EVAL_EPISODES) for k in range(full)]
    if rest:
        passes.append((first_seed + full, rest))
    return passes


def _seeds_text(passes: list[tuple[int, int]]) -> str:
    """``"20000-20003, 50 episodes each"`` (the seeds field of a record)."""
    first, last = passes[0][0], passes[-1][0]
    seeds = str(first) if first == last else f"{first}-{last}"
    if all(n == EVAL_EPISODES for _, n in passes):
        return f"{seeds}, {EVAL_EPISODES} episodes each"
    if len(passes) == 1:
        return f"{seeds}, {passes[0][1]} episodes"
    return f"{seeds}, {EVAL_EPISODES} episodes each ({passes[-1][1]} on seed {last})"


def heldout_record(
    act: Callable[[np.ndarray], np.ndarray], task: str, episodes: int = HELDOUT_EPISODES, first_seed: int = HELDOUT_SEED
) -> dict[str, Any]:
    """Evaluate one deterministic actor on the held-out seeds.

    :param act: maps one raw observation to an action (normalization included).
    :param task: Meta-World task name.
    :param episodes: episodes in all (see :func:`heldout_passes`).
    :param first_seed: seed of the first pass.
    :raises ConfigError: ``episodes`` below 1.
    :raises UnknownTaskError: Meta-World does not know ``task``.
    :return: ``{episodes, successes, success, wilson95: [lo, hi], seeds, first_seed, last_seed,
        policylib_version}``.
    """
    from policylib.train.evaluate import evaluate

    passes = heldout_passes(episodes, first_seed)
    successes = sum(sum(evaluate(act, task, episodes=n, seed=seed).successes) for seed, n in passes)
    lo, hi = wilson_interval(successes, episodes)
    return {
        "episodes": episodes,
        "successes": successes,
        "success": successes / episodes,
        "wilson95": [lo, hi],
        "seeds": _seeds_text(passes),
        "first_seed": passes[0][0],
        "last_seed": passes[-1][0],
        "policylib_version": __version__,
    }


def library_policies(listing: dict[str, Any], tasks: list[str] | None = None) -> list[tuple[str, str]]:
    """The policies of a listing to evaluate: ``(key, task)``, the base first (key :data:`BASE`).

    Without ``tasks``: the base (unless its task is not a Meta-World task, as in a
    placeholder library) and every task of the listing. With ``tasks``: those, where the
    base's task names the base.

    :param listing: a library listing (:func:`policylib.library.read_listing`).
    :param tasks: task names to select, or ``None`` for all.
    :raises UnknownTaskError: a task that names no policy of the listing.
    :return: the selected policies in listing order.
    """
    from policylib.train.envs import list_tasks

    base_task = listing["base"]["task"]
    every = [(BASE, base_task), *((t, t) for t in listing["tasks"])]
    if tasks is None:
        known = set(list_tasks())
        if base_task not in known:
            logger.warning("skipping the base: its task %r is not a Meta-World task", base_task)
        return [(k, t) for k, t in every if k != BASE or t in known]
    unknown = [t for t in tasks if t not in {t for _, t in every}]
    if unknown:
        names = ", ".join(f"{t} (base)" if k == BASE else t for k, t in every)
        raise UnknownTaskError(f"task(s) {', '.join(unknown)} name no policy of the library; its policies: {names}")
    return [(k, t) for k, t in every if t in tasks]


def _base_actor(runtime: Any) -> Any:
    """The deterministic NumPy actor of the runtime's base, with the base's own normalization."""
    from safetensors.numpy import load

    from policylib.serve.actor import Actor

    meta = runtime.fleet.base_meta
    t = load(runtime.fleet.store.get(runtime.fleet.base_digest))
    space = meta.get("action_space") or {}
    return Actor(
        t,
        t["obs_rms.mean"],
        t["obs_rms.var"],
        meta["obs_norm"]["clip"],
        meta["obs_norm"]["epsilon"],
        np.asarray(space.get("low", [-1.0] * meta["act_dim"]), np.float32),
        np.asarray(space.get("high", [1.0] * meta["act_dim"]), np.float32),
        meta.get("activation", "tanh"),
    )


def _seed_span(rec: dict[str, Any]) -> tuple[int, int]:
    """First and last seed of a held-out record (older records: the first range, 50 episodes a seed)."""
    first = int(rec.get("first_seed", HELDOUT_SEED))
    last = rec.get("last_seed")
    return first, int(last) if last is not None else first + (max(1, int(rec["episodes"])) - 1) // EVAL_EPISODES


def _check_range(listing: dict[str, Any], chosen: list[tuple[str, str]], key: str, span: tuple[int, int]) -> None:
    """Refuse seeds that training may have used, or that overlap the policies' other held-out range.

    :raises ConfigError: the first seed is below :data:`HELDOUT_SEED`, or the range overlaps.
    """
    if span[0] < HELDOUT_SEED:
        raise ConfigError(f"held-out seeds start at {HELDOUT_SEED} or above (training uses seeds below), got {span[0]}")
    for k, task in chosen:
        entry = listing["base"] if k == BASE else listing["tasks"][task]
        for other in HELDOUT_KEYS:
            rec = entry.get(other)
            if other == key or not isinstance(rec, dict) or not rec.get("episodes"):
                continue
            lo, hi = _seed_span(rec)
            if span[0] <= hi and lo <= span[1]:
                raise ConfigError(
                    f"seeds {span[0]}-{span[1]} overlap the {other} seeds {lo}-{hi} of {task}: the two held-out "
                    "ranges must be independent"
                )


def evaluate_library(
    library: Path = LIBRARY_DIR,
    episodes: int = HELDOUT_EPISODES,
    tasks: list[str] | None = None,
    first_seed: int | None = None,
    second: bool = False,
) -> dict[str, dict[str, Any]]:
    """Held-out evaluation of a library's policies, recorded in its ``library.json``.

    Each policy's record goes into the listing (``base.heldout``, ``tasks.<task>.heldout``;
    with ``second``, ``heldout_second``) as soon as it is measured, together with the mark it
    gives (:func:`policylib.library.marks.apply_mark`); the listing is replaced atomically
    (:func:`adapters_store.fsio.atomic_write_text`), so an interrupted evaluation keeps the
    policies it finished. The library's store is only read (through a scratch copy).

    :param library: library directory (default: the shipped one).
    :param episodes: episodes per policy (at least 1; 200 cover 4 seeds x 50 goals).
    :param tasks: evaluate only these policies (see :func:`library_policies`).
    :param first_seed: first seed of the held-out envs (default :data:`HELDOUT_SEED`, or
        :data:`HELDOUT_SECOND_SEED` with ``second``).
    :param second: evaluate the second, independent range and record it as ``heldout_second``.
    :raises ConfigError: ``episodes`` below 1, a first seed below :data:`HELDOUT_SEED`, or a
        range that overlaps the policies' other held-out range.
    :raises UnknownTaskError: a task that names no policy of the library.
    :raises AdapterError: no library there, or an object of it fails verification.
    :return: the new records, ``{"base" or task: heldout record}``.
    """
    from policylib.serve.runtime import Runtime

    key = HELDOUT_KEYS[1] if second else HELDOUT_KEYS[0]
    if first_seed is None:
        first_seed = HELDOUT_SECOND_SEED if second else HELDOUT_SEED
    passes = heldout_passes(episodes, first_seed)  # the episode count is checked before anything runs
    listing = read_listing(library)
    bar = float(listing.get("success_bar", SUCCESS_THRESHOLD))
    chosen = library_policies(listing, tasks)
    _check_range(listing, chosen, key, (passes[0][0], passes[-1][0]))
    runtime = Runtime(open_library(library=library))
    results: dict[str, dict[str, Any]] = {}
    try:
        for k, task in chosen:
            t0 = time.perf_counter()
            act = _base_actor(runtime) if k == BASE else runtime.prepare(task, merge=True).actor
            rec = heldout_record(act, task, episodes, first_seed)
            results[k] = rec
            entry = listing["base"] if k == BASE else listing["tasks"][task]
            entry[key] = rec
            mark = apply_mark(entry, bar)
            atomic_write_text(listing_path(library), json.dumps(listing, indent=1) + "\n")
            logger.info(
                "%s %s: %s success %d/%d = %.1f%% (Wilson 95%% [%.1f, %.1f]) in %.0fs; %s",
                "base" if k == BASE else "adapter",
                task,
                key,
                rec["successes"],
                rec["episodes"],
                100 * rec["success"],
                100 * rec["wilson95"][0],
                100 * rec["wilson95"][1],
                time.perf_counter() - t0,
                mark.text(),
            )
    finally:
        runtime.close()
    return results
