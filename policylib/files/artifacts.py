"""Base and adapter file formats (safetensors + JSON metadata), and SB3 interop.

The byte-level contract (tensor names, shapes, metadata keys) lives in
:mod:`adapters_store.formats`, shared with the store so that both validate the same
rules. This module maps those files to and from torch/SB3 objects.

- A **base** file holds the full ``ActorCriticPolicy`` state (or its actor alone) plus the
  training observation-normalization statistics. Its identity is ``sha256:<hex>`` of its bytes.
- An **adapter** file holds the LoRA tensors, ``log_std`` and the task's own
  observation-normalization statistics, and names its base by digest.
- A full fine-tune is written in the base format.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from gymnasium import spaces
from safetensors.torch import load as load_tensors
from safetensors.torch import save
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy

from adapters_store import formats
from adapters_store.errors import BadInputFile, StoreError
from adapters_store.fsio import atomic_write_bytes
from adapters_store.names import digest_of
from adapters_store.readers import read_input_file
from policylib.errors import AdapterError, IncompatibleAdapterError
from policylib.family import space_meta
from policylib.lora.config import LoraConfig
from policylib.lora.policy import LoRAActorCriticPolicy, activation_class
from policylib.spec import is_critic

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecNormalize

logger = logging.getLogger(__name__)

OBS_RMS_MEAN = "obs_rms.mean"
OBS_RMS_VAR = "obs_rms.var"


@dataclass(frozen=True)
class ObsNorm:
    """Frozen observation normalization, as SB3's ``VecNormalize`` applies it::

    clip((obs - mean) / sqrt(var + epsilon), -clip, clip)
    """

    mean: np.ndarray
    var: np.ndarray
    count: float
    clip: float = 10.0
    epsilon: float = 1e-8

    @classmethod
    def from_vecnormalize(cls, venv: VecNormalize) -> ObsNorm:
        """The (float32) observation statistics and settings of a ``VecNormalize``, copied."""
        return cls(
            mean=np.asarray(venv.obs_rms.mean, dtype=np.float32).copy(),
            var=np.asarray(venv.obs_rms.var, dtype=np.float32).copy(),
            count=float(venv.obs_rms.count),
            clip=float(venv.clip_obs),
            epsilon=float(venv.epsilon),
        )

    def to_vecnormalize(self, venv: VecNormalize, count: float | None = None) -> None:
        """Set the observation statistics of ``venv`` to these (as float64, as SB3 keeps them).

        :param venv: the ``VecNormalize`` to update (its clip and epsilon settings stay).
        :param count: the sample count to give them; defaults to :attr:`count`.
        """
        venv.obs_rms.mean = self.mean.astype(np.float64)
        venv.obs_rms.var = self.var.astype(np.float64)
        venv.obs_rms.count = float(self.count if count is None else count)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """``clip((obs - mean) / sqrt(var + epsilon), -clip, clip)`` in float32."""
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip, self.clip).astype(np.float32)

    def meta(self) -> dict[str, float]:
        """The ``obs_norm`` entry of a file's metadata."""
        return {"count": self.count, "clip": self.clip, "epsilon": self.epsilon}

    def tensors(self) -> dict[str, torch.Tensor]:
        """The ``obs_rms.mean`` / ``obs_rms.var`` tensors of a file."""
        return {
            OBS_RMS_MEAN: torch.as_tensor(np.asarray(self.mean, dtype=np.float32)),
            OBS_RMS_VAR: torch.as_tensor(np.asarray(self.var, dtype=np.float32)),
        }

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> ObsNorm:
        """Inverse of :meth:`tensors` and :meth:`meta`."""
        return cls(
            mean=tensors[OBS_RMS_MEAN].numpy().copy(),
            var=tensors[OBS_RMS_VAR].numpy().copy(),
            count=float(meta["count"]),
            clip=float(meta["clip"]),
            epsilon=float(meta["epsilon"]),
        )


@dataclass(frozen=True)
class _Artifact:
    """A loaded, validated file: its digest, metadata, tensors and size in bytes."""

    digest: str
    meta: dict[str, Any]
    tensors: dict[str, torch.Tensor]
    size: int = 0

    @property
    def obs_norm(self) -> ObsNorm:
        return ObsNorm.from_tensors(self.tensors, self.meta["obs_norm"])


class BaseArtifact(_Artifact):
    """A loaded, validated base (or full fine-tune) policy file."""

    @property
    def actor_only(self) -> bool:
        return bool(self.meta.get("actor_only", False))

    def policy_state(self) -> dict[str, torch.Tensor]:
        """The ``ActorCriticPolicy`` state dict (normalization tensors removed)."""
        return {k: v for k, v in self.tensors.items() if not k.startswith("obs_rms.")}


class AdapterArtifact(_Artifact):
    """A loaded, validated LoRA adapter file."""

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def lora_config(self) -> LoraConfig:
        """The adapter's LoRA settings (``r``, ``lora_alpha``, ``target_modules``), of either format version."""
        return LoraConfig.from_meta(self.meta)

    @property
    def base_digest(self) -> str:
        return self.meta["base_digest"]

    def delta_weights(self) -> dict[str, torch.Tensor]:
        """``scaling * lora_B @ lora_A`` per target, keyed by the target's module name."""
        cfg = self.lora_config
        return {
            t: (self.tensors[f"{t}.lora_B"] @ self.tensors[f"{t}.lora_A"]) * cfg.scaling for t in cfg.target_modules
        }


# ---------------------------------------------------------------------------------------
# writing
def tensor_bytes(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> bytes:
    """The safetensors bytes of ``tensors`` (as float32) under the header ``metadata``."""
    return save({k: v.detach().to(torch.float32).contiguous() for k, v in tensors.items()}, metadata=dict(metadata))


def encode_object(tensors: Mapping[str, torch.Tensor], kind: str, meta: Mapping[str, Any]) -> bytes:
    """The safetensors bytes of an object of ``kind`` (float32 tensors, ``meta`` stamped by
    :func:`adapters_store.formats.make_metadata`); not validated."""
    return tensor_bytes(tensors, formats.make_metadata(kind, meta))


def _write(path: Path, tensors: Mapping[str, torch.Tensor], kind: str, meta: Mapping[str, Any]) -> str:
    """Write a safetensors file of ``kind`` atomically; return its digest."""
    data = encode_object(tensors, kind, meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    return str(digest_of(data))


def _net_arch(policy: ActorCriticPolicy) -> dict[str, list[int]]:
    arch = policy.net_arch if isinstance(policy.net_arch, dict) else {"pi": policy.net_arch, "vf": policy.net_arch}
    return {"pi": [int(x) for x in arch["pi"]], "vf": [int(x) for x in arch["vf"]]}


def _space_meta(space: spaces.Box) -> dict[str, Any]:
    """A Box space as base metadata: shape, bounds (``null`` where unbounded) and dtype."""
    dtype = "float64" if np.dtype(space.dtype) == np.float64 else "float32"
    return space_meta(np.ravel(space.low), np.ravel(space.high), dtype)


def base_meta(
    policy: ActorCriticPolicy, obs_norm: ObsNorm, extra: Mapping[str, Any] | None = None, actor_only: bool = False
) -> dict[str, Any]:
    """Metadata for a base file built from an SB3 policy.

    :param policy: the policy (its spaces, ``net_arch`` and activation are recorded).
        ``extra`` may add a ``family`` (:meth:`policylib.family.TaskFamily.to_meta`); without
        one the base serves Meta-World v3's tasks.
    :param obs_norm: the observation statistics stored with it.
    :param extra: more keys (``task``, ``timesteps``, ...), added last.
    :param actor_only: the file holds the actor alone.
    :return: the meta object.
    """
    meta = {
        "obs_dim": int(policy.observation_space.shape[0]),
        "act_dim": int(policy.action_space.shape[0]),
        "net_arch": _net_arch(policy),
        "activation": policy.activation_fn.__name__.lower(),
        "observation_space": _space_meta(policy.observation_space),
        "action_space": _space_meta(policy.action_space),
        "obs_norm": obs_norm.meta(),
        "actor_only": bool(actor_only),
    }
    meta.update(extra or {})
    return meta


def plain_state_dict(policy: ActorCriticPolicy) -> dict[str, torch.Tensor]:
    """A plain ``ActorCriticPolicy`` state dict of ``policy``, with any LoRA update merged into the weights."""
    return policy.merged_state_dict() if isinstance(policy, LoRAActorCriticPolicy) else policy.state_dict()


def save_base(
    path: Path,
    policy: ActorCriticPolicy,
    obs_norm: ObsNorm,
    extra: Mapping[str, Any] | None = None,
    *,
    actor_only: bool = False,
) -> str:
    """Write an SB3 ``ActorCriticPolicy`` (LoRA merged, if any) as a base file.

    :param path: the file to write (atomically).
    :param policy: the policy.
    :param obs_norm: its observation statistics.
    :param extra: more metadata (``task``, ``timesteps``, ...).
    :param actor_only: drop the critic's tensors.
    :return: the file's digest.
    """
    state = plain_state_dict(policy)
    if actor_only:
        state = {k: v for k, v in state.items() if not is_critic(k)}
    tensors = dict(state)
    tensors.update(obs_norm.tensors())
    return _write(path, tensors, formats.KIND_BASE, base_meta(policy, obs_norm, extra, actor_only))


def save_adapter(
    path: Path,
    policy: LoRAActorCriticPolicy,
    obs_norm: ObsNorm,
    base_digest: str,
    extra: Mapping[str, Any] | None = None,
    *,
    actor_only: bool = False,
) -> str:
    """Write the LoRA part of a :class:`~policylib.lora.policy.LoRAActorCriticPolicy`.

    The metadata records the policy's :class:`~policylib.lora.config.LoraConfig` under
    ``lora_config`` (adapter format version 2, see :mod:`adapters_store.formats`).

    :param path: the file to write (atomically).
    :param policy: the LoRA policy.
    :param obs_norm: the task's observation statistics.
    :param base_digest: digest of the base the policy was trained on.
    :param extra: more metadata; must hold ``task``.
    :param actor_only: drop critic tensors (the deployable form; serving needs only the actor).
    :raises AdapterError: if the metadata has no ``task`` or breaks the adapter schema.
    :return: the file's digest.
    """
    cfg = policy.lora_config.actor_only() if actor_only else policy.lora_config
    tensors = policy.lora_state_dict(actor_only=actor_only)
    tensors.update(obs_norm.tensors())
    more = dict(extra or {})
    if "task" not in more:
        raise AdapterError("adapter metadata needs a 'task'")
    try:
        meta = formats.adapter_meta_v2(
            **cfg.to_meta(), base_digest=base_digest, actor_only=bool(actor_only), obs_norm=obs_norm.meta(), **more
        )
    except StoreError as e:
        raise AdapterError(f"{path}: {e}") from None
    return _write(path, tensors, formats.KIND_ADAPTER, meta)


# ---------------------------------------------------------------------------------------
# reading
def _read_bytes(source: Path | bytes, what: str) -> tuple[bytes, str]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source), f"<{what} bytes>"

    path = Path(source)
    try:
        return read_input_file(path, what=f"the {what} file"), str(path)
    except BadInputFile as e:
        if not path.exists():
            raise AdapterError(f"{what} file not found: {path}") from None
        raise AdapterError(f"cannot read {what} file {path}: {e.reason}") from None


def _parse(data: bytes, where: str) -> formats.ParsedObject:
    try:
        return formats.parse_object(data)
    except StoreError as e:
        raise AdapterError(f"{where}: {e}") from None


def load_base(source: Path | bytes) -> BaseArtifact:
    """Read and validate a base file (path or bytes).

    :param source: the file, or its bytes.
    :raises AdapterError: not safetensors, truncated, wrong kind, bad tensors or metadata.
    :return: the loaded base.
    """
    data, where = _read_bytes(source, "base")
    try:
        parsed = formats.validate_base(data)
    except StoreError as e:
        raise AdapterError(f"{where}: {e}") from None
    return BaseArtifact(digest=str(digest_of(data)), meta=parsed.meta, tensors=load_tensors(data), size=len(data))


def load_adapter(source: Path | bytes, base: BaseArtifact) -> AdapterArtifact:
    """Read an adapter file and validate it against ``base`` (:func:`adapters_store.formats.validate_adapter`).

    :param source: the file, or its bytes.
    :param base: the base it must belong to.
    :raises IncompatibleAdapterError: the adapter names another base, or does not fit this one.
    :raises AdapterError: the file is not an adapter at all.
    :return: the loaded adapter.
    """
    data, where = _read_bytes(source, "adapter")
    parsed = _parse(data, where)
    if parsed.kind != formats.KIND_ADAPTER:
        raise AdapterError(f"{where}: expected an adapter, found a {parsed.kind!r} file")
    if parsed.meta.get("base_digest") != base.digest:
        raise IncompatibleAdapterError(
            f"{where}: adapter was trained on base {parsed.meta.get('base_digest')}, not {base.digest}"
        )
    try:
        parsed = formats.validate_adapter(parsed, base.meta)
    except StoreError as e:
        raise IncompatibleAdapterError(f"{where}: {e}") from None
    return AdapterArtifact(digest=str(parsed.digest), meta=parsed.meta, tensors=load_tensors(data), size=len(data))


# ---------------------------------------------------------------------------------------
# building SB3 policies from files
def spaces_from_meta(meta: Mapping[str, Any]) -> tuple[spaces.Box, spaces.Box]:
    """Gymnasium spaces of a base: unbounded float32 obs, the stored action bounds."""
    obs = spaces.Box(-np.inf, np.inf, shape=(int(meta["obs_dim"]),), dtype=np.float32)
    a = meta.get("action_space") or {"low": [-1.0] * meta["act_dim"], "high": [1.0] * meta["act_dim"]}
    act = spaces.Box(np.asarray(a["low"], np.float32), np.asarray(a["high"], np.float32), dtype=np.float32)
    return obs, act


def sb3_policy_kwargs(meta: Mapping[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` of an SB3 ``MlpPolicy`` with a base's architecture and activation."""
    return dict(
        net_arch=dict(pi=list(meta["net_arch"]["pi"]), vf=list(meta["net_arch"]["vf"])),
        activation_fn=activation_class(meta["activation"]),
    )


def build_policy(base: BaseArtifact, adapter: AdapterArtifact | None = None) -> ActorCriticPolicy:
    """A plain SB3 ``ActorCriticPolicy`` with the base weights and, if given, the adapter merged in.

    An actor-only base gets a zero critic (it cannot be trained, only evaluated/exported).

    :param base: the base.
    :param adapter: an adapter of that base (loaded with :func:`load_adapter`), or ``None``.
    :raises AdapterError: if the base's tensors do not fit its own architecture.
    :return: the policy, in evaluation mode.
    """
    obs_space, act_space = spaces_from_meta(base.meta)
    policy = ActorCriticPolicy(obs_space, act_space, lambda _: 0.0, **sb3_policy_kwargs(base.meta))
    state = {k: v.clone() for k, v in base.policy_state().items()}
    if adapter is not None:
        for target, delta in adapter.delta_weights().items():
            state[f"{target}.weight"] = state[f"{target}.weight"] + delta
        state["log_std"] = adapter.tensors["log_std"].clone()
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if unexpected or any(not is_critic(k) for k in missing):
        raise AdapterError(f"base tensors do not fit the policy: missing {missing}, unexpected {unexpected}")
    policy.set_training_mode(False)
    return policy


@dataclass
class LoadedPolicy:
    """What ``policylib eval`` evaluates: a built policy and its normalization."""

    policy: BasePolicy
    obs_norm: ObsNorm
    description: str
    meta: dict[str, Any] = field(default_factory=dict)


def load_policy(path: Path, base: Path | None = None) -> LoadedPolicy:
    """Load a base/full file, or an adapter merged into ``base``.

    :param path: a base, full fine-tune or adapter file.
    :param base: the base an adapter was trained on (required for an adapter).
    :raises AdapterError: unreadable files, or an adapter without ``base``.
    :raises IncompatibleAdapterError: an adapter of another base.
    :return: the policy and its normalization.
    """
    data, where = _read_bytes(path, "policy")
    if _parse(data, where).kind == formats.KIND_BASE:
        b = load_base(data)
        return LoadedPolicy(build_policy(b), b.obs_norm, f"base {b.digest}", b.meta)
    if base is None:
        raise AdapterError(f"{where} is an adapter; pass --base with the base it was trained on")
    b = load_base(base)
    a = load_adapter(data, b)
    return LoadedPolicy(build_policy(b, a), a.obs_norm, f"adapter {a.digest} on base {b.digest}", a.meta)
