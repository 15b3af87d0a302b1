"""The deployable actor: normalize, MLP, action head, clip — in NumPy, float32, no allocation.

This is the only computation on the serving hot path and in evaluations. It holds private,
read-only copies of the (LoRA-merged) actor weights and the task's normalization
statistics; the critic is never touched. Output matches SB3's deterministic
``policy.predict`` to float32 rounding.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x, out: np.maximum(x, 0.0, out=out)}


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray) and x.dtype == np.float32 and x.flags.c_contiguous and not x.flags.writeable:
        return x  # shared, immutable (e.g. the runtime's frozen base)
    return np.array(x, dtype=np.float32, order="C")


class Actor:
    """Deterministic actor built from plain ``ActorCriticPolicy`` tensor names.

    :param state: ``mlp_extractor.policy_net.{0,2,..}.weight/bias``, ``action_net.weight/bias``
        (torch tensors or arrays; LoRA already merged).
    :param mean, var, clip, epsilon: observation normalization (as ``VecNormalize``).
    :param low, high: action bounds for the final clip (as SB3's ``predict``).
    """

    __slots__ = ("layers", "head", "lowrank", "shift", "inv_std", "clip", "low", "high", "_act", "_x", "_bufs",
                 "_out", "_tmp", "obs_dim", "act_dim", "nbytes_private")

    def __init__(self, state: Mapping, mean, var, clip: float, epsilon: float, low, high, activation: str = "tanh",
                 lowrank: Mapping[str, tuple] | None = None):
        idx = sorted(int(k.split(".")[2]) for k in state if k.startswith("mlp_extractor.policy_net.") and k.endswith(".weight"))
        names = [f"mlp_extractor.policy_net.{i}" for i in idx]
        # Arrays already float32 and read-only (a shared base) are used as they are, not copied.
        self.layers = tuple((_np(state[f"{n}.weight"]), _np(state[f"{n}.bias"])) for n in names)
        self.head = (_np(state["action_net.weight"]), _np(state["action_net.bias"]))
        # Unmerged LoRA: per layer (lora_A, scaling * lora_B) or None; h = W x + sB (A x).
        lowrank = dict(lowrank or {})
        unknown = set(lowrank) - set(names) - {"action_net"}
        if unknown:
            raise ValueError(f"low-rank terms for unknown actor layers {sorted(unknown)}")
        self.lowrank = tuple(tuple(_np(t) for t in lowrank[n]) if n in lowrank else None for n in [*names, "action_net"])
        self._tmp = tuple(None if lr is None else (np.empty(lr[0].shape[0], np.float32), np.empty(lr[1].shape[0], np.float32))
                          for lr in self.lowrank)
        self.nbytes_private = sum(a.nbytes for lr in self.lowrank if lr for a in lr)
        self.shift = _np(mean)
        self.inv_std = (1.0 / np.sqrt(np.asarray(var, dtype=np.float64) + float(epsilon))).astype(np.float32)
        self.clip = np.float32(clip)
        self.low, self.high = _np(low), _np(high)
        self._act = _ACTIVATIONS[activation]
        self.obs_dim = self.layers[0][0].shape[1] if self.layers else self.head[0].shape[1]
        self.act_dim = self.head[0].shape[0]
        self._x = np.empty(self.obs_dim, np.float32)
        self._bufs = tuple(np.empty(w.shape[0], np.float32) for w, _ in self.layers)
        self._out = np.empty(self.act_dim, np.float32)
        for a in (*[w for l in self.layers for w in l], *self.head, self.shift, self.inv_std, self.low, self.high,
                  *[a for lr in self.lowrank if lr for a in lr]):
            a.setflags(write=False)

    def act_into(self, obs: np.ndarray) -> np.ndarray:
        """Compute the action for one observation into an internal buffer and return it.

        The returned array is overwritten by the next call; copy it to keep it. Not
        thread-safe: use one Actor per thread (or serialize calls).
        """
        x = self._x
        np.subtract(obs, self.shift, out=x, casting="unsafe")
        np.multiply(x, self.inv_std, out=x)
        np.clip(x, -self.clip, self.clip, out=x)
        for (w, b), lr, t, h in zip(self.layers, self.lowrank, self._tmp, self._bufs):
            np.matmul(w, x, out=h)
            if lr is not None:
                np.add(h, np.matmul(lr[1], np.matmul(lr[0], x, out=t[0]), out=t[1]), out=h)
            np.add(h, b, out=h)
            self._act(h, out=h)
            x = h
        out = self._out
        np.matmul(self.head[0], x, out=out)
        lr = self.lowrank[-1]
        if lr is not None:
            t = self._tmp[-1]
            np.add(out, np.matmul(lr[1], np.matmul(lr[0], x, out=t[0]), out=t[1]), out=out)
        np.add(out, self.head[1], out=out)
        np.clip(out, self.low, self.high, out=out)
        return out

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The action for one observation, as a new array."""
        return self.act_into(np.asarray(obs)).copy()
