"""The deployable actor: normalize, MLP, action head, clip — in NumPy, float32, no allocation.

This is the only computation on the serving hot path and in evaluations. The critic is
never touched. Output matches SB3's deterministic ``policy.predict`` to float32 rounding.

Two layouts:

- **merged** (default): private copies of the actor weights with any LoRA delta
  ``scaling * lora_B @ lora_A`` folded in and the bias stored as an extra column, so each
  layer is one BLAS ``sgemv`` (``[x; 1] @ [W | b]^T``) plus its activation: 13 NumPy calls per
  action in all. Costs one pass over the base weights (~1.3 MB) when the actor is built.
- **unmerged** (``merge=False`` with ``lowrank``): the base weights are shared, read-only,
  and each adapted layer adds ``sB (A x)`` at act time. Cheapest to build, slower to act.

Every matrix-vector product is ``np.dot``: for a 2-D by 1-D product NumPy's ``matmul``
takes a slower path.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: The MLP activations by SB3 name, each called ``f(x, out=x)`` (in place, float32). The training
#: rollouts run this actor too (:class:`policylib.train.rollout.NumpyActor`).
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x, out: np.maximum(x, np.float32(0.0), out=out)}


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    if (
        isinstance(x, np.ndarray)
        and x.dtype == np.float32
        and (x.flags.c_contiguous or x.flags.f_contiguous)
        and not x.flags.writeable
    ):
        return x  # shared, immutable (e.g. the runtime's frozen base, kept in Fortran order)
    return np.array(x, dtype=np.float32, order="C")


def _augmented(w: np.ndarray, b: np.ndarray, delta: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """``[W + sB @ A | b]`` transposed: one private, read-only, C-contiguous ``(in + 1, out)`` matrix.

    Stored transposed so that the product is ``[x; 1] @ M``, the faster of the two BLAS
    ``sgemv`` variants on these shapes.
    """
    out = np.empty((w.shape[1] + 1, w.shape[0]), np.float32)
    if delta is None:
        out[:-1] = w.T
    else:  # (sB @ A)^T = A^T @ sB^T, written in place; fastest when w is Fortran-ordered (w.T contiguous)
        np.matmul(delta[0].T, delta[1].T, out=out[:-1])
        np.add(out[:-1], w.T, out=out[:-1])
    out[-1] = b
    out.setflags(write=False)
    return out


def _check_lowrank(names: list[str], weights: list[tuple], lowrank: Mapping[str, tuple]) -> None:
    """Raise ``ValueError`` if a layer's low-rank terms ``(lora_A, scaling * lora_B)`` do not fit its weight."""
    for n, (w, _b) in zip(names, weights, strict=False):
        if n not in lowrank:
            continue
        a, sb = lowrank[n]
        if a.ndim != 2 or a.shape[1] != w.shape[1] or sb.shape != (w.shape[0], a.shape[0]):
            raise ValueError(
                f"low-rank terms of {n} have shapes {a.shape} and {sb.shape}, which do not fit its weight {w.shape}"
            )


class Actor:
    """Deterministic actor built from plain ``ActorCriticPolicy`` tensor names.

    :param state: ``mlp_extractor.policy_net.{0,2,..}.weight/bias``, ``action_net.weight/bias``
        (torch tensors or arrays).
    :param mean, var, clip, epsilon: observation normalization (as ``VecNormalize``).
    :param low, high: action bounds for the final clip (as SB3's ``predict``).
    :param activation: ``tanh`` (SB3's default for PPO) or ``relu``.
    :param lowrank: per layer name ``(lora_A, scaling * lora_B)``: LoRA terms on top of ``state``.
    :param merge: fold ``lowrank`` into private weights (fast act) instead of applying it at
        act time over shared weights. Without ``lowrank`` the weights are always private.
    :raises ValueError: low-rank terms for a layer the actor does not have, or of the wrong shape.
    """

    __slots__ = (
        "merged",
        "layers",
        "head",
        "lowrank",
        "shift",
        "inv_std",
        "clip",
        "nclip",
        "low",
        "high",
        "_act",
        "_plan",
        "_x0",
        "_hin",
        "_out",
        "_tmp",
        "obs_dim",
        "act_dim",
        "nbytes_private",
    )

    def __init__(
        self,
        state: Mapping,
        mean,
        var,
        clip: float,
        epsilon: float,
        low,
        high,
        activation: str = "tanh",
        lowrank: Mapping[str, tuple] | None = None,
        merge: bool = True,
    ):
        idx = sorted(
            int(k.split(".")[2]) for k in state if k.startswith("mlp_extractor.policy_net.") and k.endswith(".weight")
        )
        names = [f"mlp_extractor.policy_net.{i}" for i in idx]
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r} (expected one of {sorted(ACTIVATIONS)})")
        lowrank = {k: tuple(_np(t) for t in v) for k, v in dict(lowrank or {}).items()}
        unknown = set(lowrank) - set(names) - {"action_net"}
        if unknown:
            raise ValueError(f"low-rank terms for unknown actor layers {sorted(unknown)}")
        # Arrays already float32 and read-only (a shared base) are used as they are, not copied.
        layers = [(_np(state[f"{n}.weight"]), _np(state[f"{n}.bias"])) for n in names]
        head = (_np(state["action_net.weight"]), _np(state["action_net.bias"]))
        _check_lowrank([*names, "action_net"], [*layers, head], lowrank)
        self.merged = bool(merge or not lowrank)
        self.obs_dim = layers[0][0].shape[1] if layers else head[0].shape[1]
        self.act_dim = head[0].shape[0]
        dims = [self.obs_dim] + [w.shape[0] for w, _ in layers]
        # Layer inputs: dims[i] values, plus a constant 1 (the bias column of the merged layout).
        xs = [np.ones(d + 1, np.float32) for d in dims]
        self._x0 = xs[0][:-1]
        self._out = np.empty(self.act_dim, np.float32)
        if self.merged:
            self._lay_out_merged(names, layers, head, lowrank, xs)
        else:
            self._lay_out_unmerged(names, layers, head, lowrank, xs)
        self.shift = _np(mean)
        self.inv_std = (1.0 / np.sqrt(np.asarray(var, dtype=np.float64) + float(epsilon))).astype(np.float32)
        self.clip, self.nclip = np.float32(clip), np.float32(-clip)
        self.low, self.high = _np(low), _np(high)
        self._act = ACTIVATIONS[activation]
        kept = (
            ()
            if self.merged
            else (*[w for layer in layers for w in layer], *head, *[a for lr in lowrank.values() for a in lr])
        )
        for a in (self.shift, self.inv_std, self.low, self.high, *kept):
            a.setflags(write=False)

    def _lay_out_merged(self, names, layers, head, lowrank, xs) -> None:
        """Private ``[W + sB A | b]`` matrices; each layer reads ``[x; 1]`` and writes the next ``x``."""
        self.layers = tuple(_augmented(w, b, lowrank.get(n)) for n, (w, b) in zip(names, layers, strict=False))
        self.head = _augmented(*head, lowrank.get("action_net"))
        self.lowrank = ()
        self._tmp = ()
        self._plan = tuple(zip(self.layers, xs[:-1], [x[:-1] for x in xs[1:]], strict=False))
        self._hin = xs[-1]
        self.nbytes_private = sum(a.nbytes for a in (*self.layers, self.head))

    def _lay_out_unmerged(self, names, layers, head, lowrank, xs) -> None:
        """The shared base weights, the low-rank terms beside them, and scratch buffers for ``A x``."""
        self.layers = tuple(layers)
        self.head = head
        self.lowrank = tuple(lowrank.get(n) for n in [*names, "action_net"])
        self._tmp = tuple(
            None if lr is None else (np.empty(lr[0].shape[0], np.float32), np.empty(lr[1].shape[0], np.float32))
            for lr in self.lowrank
        )
        ins, outs = [x[:-1] for x in xs[:-1]], [x[:-1] for x in xs[1:]]
        self._plan = tuple(zip(self.layers, self.lowrank, self._tmp, ins, outs, strict=False))
        self._hin = xs[-1][:-1]
        self.nbytes_private = sum(a.nbytes for lr in self.lowrank if lr for a in lr)

    def act_into(self, obs: np.ndarray) -> np.ndarray:
        """Compute the action for one observation into an internal buffer and return it.

        The returned array is overwritten by the next call; copy it to keep it. Not
        thread-safe: use one Actor per thread (or serialize calls).
        """
        x = self._x0
        np.subtract(obs, self.shift, out=x, casting="unsafe")
        np.multiply(x, self.inv_std, out=x)
        np.minimum(x, self.clip, out=x)
        np.maximum(x, self.nclip, out=x)
        act, out = self._act, self._out
        if self.merged:
            for w, xin, h in self._plan:  # xin = [x; 1], h = the next layer's x
                np.dot(xin, w, out=h)
                act(h, out=h)
            np.dot(self._hin, self.head, out=out)
        else:
            for (w, b), lr, t, xin, h in self._plan:
                np.dot(w, xin, out=h)
                if lr is not None:
                    np.dot(lr[0], xin, out=t[0])
                    np.add(h, np.dot(lr[1], t[0], out=t[1]), out=h)
                np.add(h, b, out=h)
                act(h, out=h)
            x = self._hin
            np.dot(self.head[0], x, out=out)
            lr = self.lowrank[-1]
            if lr is not None:
                t = self._tmp[-1]
                np.add(out, np.dot(lr[1], np.dot(lr[0], x, out=t[0]), out=t[1]), out=out)
            np.add(out, self.head[1], out=out)
        np.minimum(out, self.high, out=out)
        np.maximum(out, self.low, out=out)
        return out

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The action for one observation, as a new array."""
        return self.act_into(np.asarray(obs)).copy()
