"""Many actions in one pass: the acts of several robots, computed together.

:func:`act_batch` computes one action per row of an observation matrix, each row by its own
:class:`~policylib.serve.actor.Actor`, with matrix-matrix products instead of one
matrix-vector product per action:

- rows whose actors are **unmerged** over the same shared base weights form one *bucket*: each
  layer's base product ``X W^T + b`` is computed once for the whole bucket (the base's
  weights are read once per batch, not once per row), then each adapter's low-rank part
  ``scaling * lora_B (lora_A x)`` is added to its own rows (as multi-LoRA servers do);
- rows whose actors are **merged** (a folded copy) are computed per folded copy, one product
  ``[X | 1] [W + sB A | b]^T`` per layer for the rows that share it.

Rows are grouped by a caller-given key that names the adapter (the rows of one key share the
normalization, the low-rank terms and the bounds of their first actor: the caller keys rows by
adapter digest, whose bytes fix all of them). Every size comes from the actors' own weights:
nothing here assumes an observation or action dimension. Rows are independent: a row that holds
NaN or Inf gives a non-finite action in that row only.

The actors are only read (their weights are immutable; their per-call buffers are not used),
so no actor lock is taken. This module needs NumPy only.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np

from policylib.serve.actor import Actor


def _segments(keys: Sequence[Hashable], actors: Sequence[Actor]) -> tuple[np.ndarray, list[tuple[int, int, Actor]]]:
    """The row order (unmerged rows of one base first, by adapter; then the merged rows, by copy)
    and the ``(start, stop, actor)`` segments of that order, one per key."""
    groups: dict[Hashable, list[int]] = {}
    first: dict[Hashable, Actor] = {}
    for i, (k, a) in enumerate(zip(keys, actors, strict=True)):
        g = (a.merged, id(a.layers[0][0]) if not a.merged and a.layers else 0, k)
        if g not in groups:
            groups[g], first[g] = [], a
        groups[g].append(i)
    order: list[int] = []
    segments = []
    for g in sorted(groups, key=lambda g: (g[0], g[1])):  # unmerged buckets contiguous, then merged
        start = len(order)
        order.extend(groups[g])
        segments.append((start, len(order), first[g]))
    return np.asarray(order, np.intp), segments


def _buckets(segments: list[tuple[int, int, Actor]]) -> list[tuple[int, int, list[tuple[int, int, Actor]]]]:
    """Consecutive unmerged segments over the same base weights, as ``(start, stop, segments)``."""
    out: list[tuple[int, int, list]] = []
    for s in segments:
        a = s[2]
        if a.merged:
            continue
        if out and out[-1][2][0][2].layers[0][0] is a.layers[0][0]:
            start, _, segs = out[-1]
            segs.append(s)
            out[-1] = (start, s[1], segs)
        else:
            out.append((s[0], s[1], [s]))
    return out


def _normalize(x: np.ndarray, segments: list[tuple[int, int, Actor]]) -> None:
    """Each segment's rows normalized and clipped by its actor, in place."""
    for start, stop, a in segments:
        v = x[start:stop]
        np.subtract(v, a.shift, out=v)
        np.multiply(v, a.inv_std, out=v)
        np.clip(v, a.nclip, a.clip, out=v)


def _layer(x: np.ndarray, h: np.ndarray, segments, buckets, index: int) -> None:
    """One hidden layer (``index``; ``-1``: the head) for every row, into ``h`` (before the activation)."""
    for start, stop, segs in buckets:
        a0 = segs[0][2]
        w, b = a0.head if index < 0 else a0.layers[index]
        hv = h[start:stop]
        np.dot(x[start:stop], w.T, out=hv)
        np.add(hv, b, out=hv)
        for s0, s1, a in segs:
            lr = a.lowrank[index]
            if lr is not None:
                hs = h[s0:s1]
                np.add(hs, np.dot(np.dot(x[s0:s1], lr[0].T), lr[1].T), out=hs)
    for s0, s1, a in segments:
        if a.merged:
            m = a.head if index < 0 else a.layers[index]
            hs = h[s0:s1]
            np.dot(x[s0:s1], m[:-1], out=hs)
            np.add(hs, m[-1], out=hs)


def act_batch(keys: Sequence[Hashable], actors: Sequence[Actor], obs: np.ndarray) -> np.ndarray:
    """The action of each row of ``obs``, row ``i`` computed by ``actors[i]``.

    :param keys: one per row: rows with equal keys share an adapter (the first such row's actor
        computes them all); the serving loop passes the adapter digest.
    :param actors: one per row (unmerged or merged, any mix).
    :param obs: ``(rows, obs_dim)`` raw observations (float32); not modified.
    :raises ValueError: ``keys``, ``actors`` and ``obs`` disagree on the number of rows, or an
        actor's input size differs from ``obs``'s width.
    :return: a new ``(rows, act_dim)`` float32 array, each row clipped to its actor's bounds.
        Equal, to float32 rounding, to each actor's :meth:`~Actor.act_into` of its row.
    """
    n = len(actors)
    if obs.ndim != 2 or obs.shape[0] != n or len(keys) != n:
        raise ValueError(f"act_batch needs one key and one actor per observation row: {len(keys)}, {n}, {obs.shape}")
    widths = {a.obs_dim for a in actors}
    if n and widths != {obs.shape[1]}:
        raise ValueError(f"observations of {obs.shape[1]} values for actors that take {sorted(widths)}")
    if n == 0:
        return np.empty((0, 0), np.float32)
    order, segments = _segments(keys, actors)
    buckets = _buckets(segments)
    x = np.take(obs, order, axis=0).astype(np.float32, copy=False)
    _normalize(x, segments)
    a0 = segments[0][2]
    for index in range(len(a0.layers)):
        h = np.empty((n, _width(a0, index)), np.float32)
        _layer(x, h, segments, buckets, index)
        for s0, s1, a in segments if len({s[2]._act for s in segments}) > 1 else [(0, n, a0)]:
            a._act(h[s0:s1], out=h[s0:s1])
        x = h
    out = np.empty((n, a0.act_dim), np.float32)
    _layer(x, out, segments, buckets, -1)
    for s0, s1, a in segments:
        np.clip(out[s0:s1], a.low, a.high, out=out[s0:s1])
    result = np.empty_like(out)
    result[order] = out
    return result


def _width(a: Actor, index: int) -> int:
    """The output width of hidden layer ``index`` of ``a`` (either layout)."""
    return a.layers[index].shape[1] if a.merged else a.layers[index][0].shape[0]
