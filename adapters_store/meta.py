"""Schemas of the ``policylib.meta`` JSON object of bases and adapters.

An adapter records its LoRA settings in PEFT's vocabulary.  Format version 2 keeps
them in one object::

    "lora_config": {"r": 8, "lora_alpha": 16.0, "target_modules": ["action_net", ...]}

Format version 1 kept the same three settings as flat keys ``rank``, ``lora_alpha`` and
``targets``.  Both are read; :func:`lora_config` returns the same validated view
``{"r", "lora_alpha", "target_modules"}`` for either, so no reader needs to know which
version an adapter was written in.  :func:`adapter_meta_v2` builds a version 2 meta.

Standard library only.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from typing import Any

from .bounds import MAX_LORA_SCALING, MAX_OBS_CLIP, MAX_OBS_EPSILON
from .errors import BadMetadata, InvalidName
from .names import DIGEST_PATTERN, validate_task_name
from .safetensors_header import where

__all__ = [
    "FORMAT_V1",
    "FORMAT_V2",
    "LORA_CONFIG_KEY",
    "LORA_CONFIG_FIELDS",
    "V1_LORA_KEYS",
    "is_critic_module",
    "adapter_meta_version",
    "lora_config",
    "check_base_meta",
    "check_adapter_meta",
    "adapter_meta_v2",
    "upgrade_adapter_meta",
]

#: Format version with flat LoRA keys (``rank``, ``lora_alpha``, ``targets``).
FORMAT_V1 = "1"
#: Format version with the LoRA settings under :data:`LORA_CONFIG_KEY`.
FORMAT_V2 = "2"
#: Key of the LoRA settings object in a version 2 adapter meta.
LORA_CONFIG_KEY = "lora_config"
#: The keys of the ``lora_config`` object (PEFT's ``LoraConfig`` names).
LORA_CONFIG_FIELDS = ("r", "lora_alpha", "target_modules")
#: Version 1 keys of the same settings, in the order of :data:`LORA_CONFIG_FIELDS`.
V1_LORA_KEYS = ("rank", "lora_alpha", "targets")

_VALUE_NET = "mlp_extractor.value_net"
_TARGET_RE = re.compile(r"(mlp_extractor\.(policy_net|value_net)\.\d+|action_net|value_net)")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def is_critic_module(name: str) -> bool:
    """Return ``True`` for critic (value) modules: ``mlp_extractor.value_net.*`` and ``value_net``."""
    return name == "value_net" or name.startswith("value_net.") or name.startswith(_VALUE_NET + ".")


def _check_pos_int(meta: Mapping[str, Any], key: str, w: str, what: str, label: str | None = None) -> int:
    label = label or key
    if key not in meta:
        raise BadMetadata(f"{w}missing metadata key {label!r} in {what} meta")
    v = meta[key]
    if not _is_int(v) or v <= 0:
        raise BadMetadata(f"{w}metadata key {label!r} in {what} meta must be a positive integer, got {v!r}")
    return v


def _check_obs_norm(meta: Mapping[str, Any], w: str, what: str) -> None:
    if "obs_norm" not in meta:
        raise BadMetadata(f"{w}missing metadata key 'obs_norm' in {what} meta")
    on = meta["obs_norm"]
    if not isinstance(on, dict):
        raise BadMetadata(f"{w}metadata key 'obs_norm' in {what} meta must be an object, got {on!r}")
    for k in ("count", "clip", "epsilon"):
        if k not in on:
            raise BadMetadata(f"{w}missing metadata key 'obs_norm.{k}' in {what} meta")
        if not _is_number(on[k]):
            raise BadMetadata(f"{w}metadata key 'obs_norm.{k}' in {what} meta must be a finite number, got {on[k]!r}")
    if on["count"] < 0:
        raise BadMetadata(f"{w}metadata key 'obs_norm.count' in {what} meta must be >= 0, got {on['count']!r}")
    for k, hi in (("clip", MAX_OBS_CLIP), ("epsilon", MAX_OBS_EPSILON)):
        if not 0 < on[k] <= hi:
            raise BadMetadata(
                f"{w}metadata key 'obs_norm.{k}' in {what} meta must be > 0 and <= {hi:g} "
                f"(adapters_store.bounds), got {on[k]!r}"
            )


def check_base_meta(meta: Mapping[str, Any], *, source: str | None = None) -> None:
    """Check the schema of a base's meta object (the same in both format versions).

    Required: ``obs_dim`` (int > 0), ``act_dim`` (int > 0),
    ``net_arch`` (``{"pi": [int > 0, ...], "vf": [int > 0, ...]}``, non-empty),
    ``activation`` (str), ``obs_norm`` (``{"count", "clip", "epsilon"}`` finite
    numbers, ``count >= 0``, ``clip`` and ``epsilon`` > 0 and within
    :mod:`adapters_store.bounds`); optional ``actor_only`` must be a bool; optional
    ``observation_space`` / ``action_space`` (``{"shape": [dim], "low", "high", "dtype"}``, each
    bound a number or ``null`` for unbounded) and ``family`` (``{"name", "tasks"}``, valid task names).

    :param meta: the decoded ``policylib.meta`` object.
    :param source: file name or digest for error messages.
    :raises BadMetadata: naming the offending key.
    """
    w = where(source)
    if not isinstance(meta, Mapping):
        raise BadMetadata(f"{w}base meta must be a JSON object, got {type(meta).__name__}")
    _check_pos_int(meta, "obs_dim", w, "base")
    _check_pos_int(meta, "act_dim", w, "base")
    if "net_arch" not in meta:
        raise BadMetadata(f"{w}missing metadata key 'net_arch' in base meta")
    na = meta["net_arch"]
    if not isinstance(na, dict):
        raise BadMetadata(f"{w}metadata key 'net_arch' in base meta must be an object with 'pi' and 'vf', got {na!r}")
    for k in ("pi", "vf"):
        if k not in na:
            raise BadMetadata(f"{w}missing metadata key 'net_arch.{k}' in base meta")
        lst = na[k]
        if not isinstance(lst, list) or not lst or not all(_is_int(x) and x > 0 for x in lst):
            raise BadMetadata(
                f"{w}metadata key 'net_arch.{k}' in base meta must be a non-empty list of positive integers, got {lst!r}"
            )
    if "activation" not in meta:
        raise BadMetadata(f"{w}missing metadata key 'activation' in base meta")
    if not isinstance(meta["activation"], str):
        raise BadMetadata(f"{w}metadata key 'activation' in base meta must be a string, got {meta['activation']!r}")
    _check_obs_norm(meta, w, "base")
    if "actor_only" in meta and not isinstance(meta["actor_only"], bool):
        raise BadMetadata(f"{w}metadata key 'actor_only' in base meta must be a boolean, got {meta['actor_only']!r}")
    _check_space(meta, "observation_space", meta["obs_dim"], w)
    _check_space(meta, "action_space", meta["act_dim"], w)
    _check_family(meta, w)


def _check_bounds(space: Mapping[str, Any], key: str, side: str, dim: int, w: str) -> None:
    label = f"{key}.{side}"
    v = space.get(side)
    if v is None:
        return
    if not isinstance(v, list) or len(v) != dim or not all(x is None or _is_number(x) for x in v):
        raise BadMetadata(
            f"{w}metadata key {label!r} in base meta must be a list of {dim} finite numbers or nulls "
            f"(null: unbounded), got {v!r}"
        )


def _check_space(meta: Mapping[str, Any], key: str, dim: int, w: str) -> None:
    """Optional ``observation_space`` / ``action_space``: ``{"shape": [dim], "low", "high", "dtype"}``."""
    if key not in meta:
        return
    space = meta[key]
    if not isinstance(space, dict):
        raise BadMetadata(f"{w}metadata key {key!r} in base meta must be an object, got {space!r}")
    if "shape" in space and space["shape"] != [dim]:
        raise BadMetadata(f"{w}metadata key '{key}.shape' in base meta must be [{dim}], got {space['shape']!r}")
    if space.get("dtype", "float32") not in ("float32", "float64"):
        raise BadMetadata(
            f"{w}metadata key '{key}.dtype' in base meta must be float32 or float64, got {space['dtype']!r}"
        )
    for side in ("low", "high"):
        _check_bounds(space, key, side, dim, w)
    lo, hi = space.get("low"), space.get("high")
    if (
        lo is not None
        and hi is not None
        and any(a is not None and b is not None and a > b for a, b in zip(lo, hi, strict=True))
    ):
        raise BadMetadata(f"{w}metadata key {key!r} in base meta has a low bound above its high bound")


def _check_family(meta: Mapping[str, Any], w: str) -> None:
    """Optional ``family``: ``{"name": str, "tasks": [task name, ...], "description": str}``."""
    if "family" not in meta:
        return
    fam = meta["family"]
    if not isinstance(fam, dict) or not isinstance(fam.get("name"), str) or not fam["name"]:
        raise BadMetadata(
            f"{w}metadata key 'family' in base meta must be an object with a non-empty 'name', got {fam!r}"
        )
    tasks = fam.get("tasks", [])
    if not isinstance(tasks, list):
        raise BadMetadata(f"{w}metadata key 'family.tasks' in base meta must be a list of task names, got {tasks!r}")
    for t in tasks:
        try:
            validate_task_name(t)
        except InvalidName as e:
            raise BadMetadata(f"{w}metadata key 'family.tasks' in base meta: {e}") from None
    if len(set(tasks)) != len(tasks):
        raise BadMetadata(f"{w}metadata key 'family.tasks' in base meta has duplicates")


def adapter_meta_version(meta: Mapping[str, Any]) -> str:
    """Return the format version an adapter meta's layout belongs to.

    :return: :data:`FORMAT_V2` if it has a ``lora_config`` key, else :data:`FORMAT_V1`.
    """
    return FORMAT_V2 if LORA_CONFIG_KEY in meta else FORMAT_V1


def _check_layout(meta: Mapping[str, Any], version: str, w: str) -> None:
    """Check that the LoRA keys of ``meta`` are those of ``version``, not a mix of both."""
    if version == FORMAT_V1:
        if LORA_CONFIG_KEY in meta:
            raise BadMetadata(
                f"{w}metadata key {LORA_CONFIG_KEY!r} in adapter meta belongs to format version {FORMAT_V2}, "
                f"but the object declares version {FORMAT_V1}"
            )
        return
    if LORA_CONFIG_KEY not in meta:
        raise BadMetadata(f"{w}missing metadata key {LORA_CONFIG_KEY!r} in adapter meta (format version {version})")
    flat = [k for k in V1_LORA_KEYS if k in meta]
    if flat:
        raise BadMetadata(
            f"{w}flat key(s) {flat} in adapter meta belong to format version {FORMAT_V1}; "
            f"version {version} records the LoRA settings only in {LORA_CONFIG_KEY!r}"
        )


def _lora_fields(meta: Mapping[str, Any], version: str, w: str) -> tuple[Mapping[str, Any], dict[str, str]]:
    """Return the mapping that holds the LoRA settings and, per field, its key in that mapping."""
    if version == FORMAT_V1:
        return meta, dict(zip(LORA_CONFIG_FIELDS, V1_LORA_KEYS, strict=True))
    cfg = meta[LORA_CONFIG_KEY]
    if not isinstance(cfg, dict):
        raise BadMetadata(
            f"{w}metadata key {LORA_CONFIG_KEY!r} in adapter meta must be an object with keys "
            f"{list(LORA_CONFIG_FIELDS)}, got {cfg!r}"
        )
    unknown = sorted(set(cfg) - set(LORA_CONFIG_FIELDS))
    if unknown:
        raise BadMetadata(
            f"{w}unknown key(s) {unknown} in adapter meta {LORA_CONFIG_KEY!r} (allowed: {list(LORA_CONFIG_FIELDS)})"
        )
    return cfg, {k: k for k in LORA_CONFIG_FIELDS}


def _check_targets(targets: object, label: str, w: str) -> list[str]:
    if not isinstance(targets, list) or not targets or not all(isinstance(t, str) for t in targets):
        raise BadMetadata(
            f"{w}metadata key {label!r} in adapter meta must be a non-empty list of module names, got {targets!r}"
        )
    if len(set(targets)) != len(targets):
        raise BadMetadata(f"{w}metadata key {label!r} in adapter meta has duplicates: {targets!r}")
    for t in targets:
        if not _TARGET_RE.fullmatch(t):
            raise BadMetadata(
                f"{w}unknown target module {t!r} in adapter meta {label!r} "
                "(allowed: mlp_extractor.policy_net.<i>, mlp_extractor.value_net.<i>, action_net, value_net)"
            )
    return list(targets)


def lora_config(meta: Mapping[str, Any], *, source: str | None = None) -> dict[str, Any]:
    """Return an adapter's validated LoRA settings, whatever its format version.

    :param meta: an adapter meta object, version 1 (flat ``rank``, ``lora_alpha``,
        ``targets``) or version 2 (``lora_config``); the layout is taken from its keys.
    :param source: file name or digest for error messages.
    :return: a new dict ``{"r": int, "lora_alpha": number, "target_modules": [str, ...]}``.
    :raises BadMetadata: a setting is missing or invalid, the two layouts are mixed, or
        ``lora_config`` holds an unknown key.
    """
    w = where(source)
    if not isinstance(meta, Mapping):
        raise BadMetadata(f"{w}adapter meta must be a JSON object, got {type(meta).__name__}")
    version = adapter_meta_version(meta)
    _check_layout(meta, version, w)
    fields, keys = _lora_fields(meta, version, w)
    label = {f: keys[f] if version == FORMAT_V1 else f"{LORA_CONFIG_KEY}.{f}" for f in LORA_CONFIG_FIELDS}
    r = _check_pos_int(fields, keys["r"], w, "adapter", label["r"])
    if keys["lora_alpha"] not in fields:
        raise BadMetadata(f"{w}missing metadata key {label['lora_alpha']!r} in adapter meta")
    alpha = fields[keys["lora_alpha"]]
    if not _is_number(alpha) or alpha <= 0:
        raise BadMetadata(
            f"{w}metadata key {label['lora_alpha']!r} in adapter meta must be a number > 0, got {alpha!r}"
        )
    try:
        scaling = alpha / r
    except OverflowError:  # an r too large for a float: the scaling is all but 0
        scaling = 0.0
    if scaling > MAX_LORA_SCALING:
        raise BadMetadata(
            f"{w}LoRA scaling lora_alpha / r = {alpha!r} / {r} = {scaling:.6g} in adapter meta is above "
            f"the bound {MAX_LORA_SCALING:g} (adapters_store.bounds)"
        )
    if keys["target_modules"] not in fields:
        raise BadMetadata(f"{w}missing metadata key {label['target_modules']!r} in adapter meta")
    targets = _check_targets(fields[keys["target_modules"]], label["target_modules"], w)
    return {"r": r, "lora_alpha": alpha, "target_modules": targets}


def check_adapter_meta(meta: Mapping[str, Any], *, source: str | None = None, version: str | None = None) -> None:
    """Check the schema of an adapter's meta object (without its base).

    Required: ``task`` (str), the LoRA settings (see :func:`lora_config`: ``r`` int > 0,
    ``lora_alpha`` number > 0 with ``lora_alpha / r`` at most
    :data:`~adapters_store.bounds.MAX_LORA_SCALING`, ``target_modules`` a non-empty list of
    distinct Linear module names), ``base_digest`` (``sha256:<64 hex>``), ``actor_only`` (bool),
    ``obs_norm``.  With ``actor_only`` true no critic module may be a target.

    :param meta: the decoded ``policylib.meta`` object.
    :param source: file name or digest for error messages.
    :param version: the format version the object declares; its meta must use that
        version's layout.  ``None`` takes the layout from the keys.
    :raises BadMetadata: naming the offending key.
    """
    w = where(source)
    if not isinstance(meta, Mapping):
        raise BadMetadata(f"{w}adapter meta must be a JSON object, got {type(meta).__name__}")
    if "task" not in meta:
        raise BadMetadata(f"{w}missing metadata key 'task' in adapter meta")
    if not isinstance(meta["task"], str) or not meta["task"]:
        raise BadMetadata(f"{w}metadata key 'task' in adapter meta must be a non-empty string, got {meta['task']!r}")
    if version is not None:
        _check_layout(meta, version, w)
    cfg = lora_config(meta, source=source)
    if "base_digest" not in meta:
        raise BadMetadata(f"{w}missing metadata key 'base_digest' in adapter meta")
    bd = meta["base_digest"]
    if not isinstance(bd, str) or not DIGEST_PATTERN.fullmatch(bd):
        raise BadMetadata(f"{w}metadata key 'base_digest' in adapter meta must be 'sha256:<64 hex>', got {bd!r}")
    if "actor_only" not in meta:
        raise BadMetadata(f"{w}missing metadata key 'actor_only' in adapter meta")
    if not isinstance(meta["actor_only"], bool):
        raise BadMetadata(f"{w}metadata key 'actor_only' in adapter meta must be a boolean, got {meta['actor_only']!r}")
    if meta["actor_only"]:
        critic = [t for t in cfg["target_modules"] if is_critic_module(t)]
        if critic:
            raise BadMetadata(f"{w}adapter is actor_only but targets critic module(s) {critic!r}")
    _check_obs_norm(meta, w, "adapter")


def adapter_meta_v2(
    *,
    task: str,
    r: int,
    lora_alpha: float,
    target_modules: Iterable[str],
    base_digest: str,
    actor_only: bool,
    obs_norm: Mapping[str, float],
    **extra: Any,
) -> dict[str, Any]:
    """Build and check a format version 2 adapter meta.

    Pass the result to :func:`adapters_store.formats.make_metadata` (``"adapter"``), which
    stamps it as version 2.

    :param task: the task the adapter was trained for.
    :param r: LoRA rank (PEFT's ``r``), > 0.
    :param lora_alpha: LoRA alpha, > 0; the update is scaled by ``lora_alpha / r``.
    :param target_modules: the distinct Linear modules of the base that carry LoRA.
    :param base_digest: digest of the base the adapter was trained on.
    :param actor_only: the adapter leaves the critic untouched.
    :param obs_norm: ``{"count", "clip", "epsilon"}`` of the observation normaliser.
    :param extra: further keys (seed, timesteps, ...), stored as they are.
    :return: the meta object.
    :raises BadMetadata: a value violates the adapter schema.
    """
    meta: dict[str, Any] = {
        **extra,
        "task": task,
        LORA_CONFIG_KEY: {"r": r, "lora_alpha": lora_alpha, "target_modules": list(target_modules)},
        "base_digest": str(base_digest),
        "actor_only": actor_only,
        "obs_norm": dict(obs_norm),
    }
    check_adapter_meta(meta, version=FORMAT_V2)
    return meta


def upgrade_adapter_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Return a version 2 copy of an adapter meta (a version 2 meta is returned as a checked copy).

    :param meta: an adapter meta of either version.
    :return: the same settings with the LoRA keys under ``lora_config``.
    :raises BadMetadata: ``meta`` does not follow the adapter schema.
    """
    check_adapter_meta(meta)
    cfg = lora_config(meta)
    out = {k: v for k, v in meta.items() if k not in V1_LORA_KEYS}
    out[LORA_CONFIG_KEY] = cfg
    return out
