"""On-disk formats of base policies and LoRA adapters, and their validation.

This module is the byte contract between the store and :mod:`policylib.files.artifacts`.

Both kinds are `safetensors <https://github.com/huggingface/safetensors>`_
files: an 8-byte little-endian ``u64`` header length ``N``, ``N`` bytes of a
JSON header, then the raw tensor data (parsed by
:mod:`adapters_store.safetensors_header`).  The header's ``__metadata__`` map
(``str -> str``) carries:

``policylib.kind`` (:data:`KIND_KEY`)
    ``"base"`` or ``"adapter"``.
``policylib.format_version`` (:data:`VERSION_KEY`)
    ``"2"`` (:data:`FORMAT_VERSION`, written) or ``"1"`` (still read); see
    :data:`FORMAT_VERSIONS`.
``policylib.meta`` (:data:`META_KEY`)
    a strict JSON object (no ``NaN``/``Infinity``) with the kind's metadata
    (schemas in :mod:`adapters_store.meta`).

The two versions differ only in an adapter's meta: version 2 keeps the LoRA
settings in one object ``lora_config = {"r", "lora_alpha", "target_modules"}``,
version 1 kept them as flat keys ``rank``, ``lora_alpha``, ``targets``.
:func:`lora_config` reads either.  A base's meta is the same in both.

All tensors are ``F32``.  The tensor set of a base is given by
:func:`expected_base_tensors`; that of an adapter by
:func:`expected_adapter_tensors`, whose dimensions come from its base.

Validation is strict: the header is bounded (:data:`MAX_HEADER_BYTES`), the
JSON must be well formed without duplicate keys, tensor data offsets must be
contiguous, in bounds and cover the data section exactly, names, dtypes and
shapes must be exactly the expected ones, and every value must be finite and inside the
bound of its kind (:mod:`adapters_store.bounds`, checked by :mod:`adapters_store.values`).

Nothing here imports torch; only :mod:`json`, :mod:`struct` and :mod:`numpy`.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import BadMetadata, BadTensor, IncompatibleAdapter, InvalidObject
from .meta import (
    FORMAT_V1,
    FORMAT_V2,
    LORA_CONFIG_KEY,
    adapter_meta_v2,
    adapter_meta_version,
    check_adapter_meta,
    check_base_meta,
    is_critic_module,
    lora_config,
    upgrade_adapter_meta,
)
from .names import Digest, digest_of
from .safetensors_header import DTYPE_SIZES, MAX_HEADER_BYTES, TensorInfo, fmt_shape, read_header, strict_json, where
from .values import check_values

__all__ = [
    "KIND_KEY",
    "VERSION_KEY",
    "META_KEY",
    "FORMAT_VERSION",
    "FORMAT_VERSIONS",
    "FORMAT_V1",
    "FORMAT_V2",
    "LORA_CONFIG_KEY",
    "MAX_HEADER_BYTES",
    "KIND_BASE",
    "KIND_ADAPTER",
    "KINDS",
    "KIND_SIGNATURE",
    "OBJECT_KINDS",
    "DTYPE",
    "DTYPE_SIZES",
    "TensorInfo",
    "ParsedObject",
    "linear_layer_shapes",
    "is_critic_module",
    "expected_base_tensors",
    "expected_adapter_tensors",
    "check_base_meta",
    "check_adapter_meta",
    "lora_config",
    "adapter_meta_v2",
    "adapter_meta_version",
    "upgrade_adapter_meta",
    "upgrade_adapter",
    "make_metadata",
    "read_header",
    "parse_object",
    "validate_base",
    "validate_adapter",
]

KIND_KEY = "policylib.kind"
VERSION_KEY = "policylib.format_version"
META_KEY = "policylib.meta"
#: The format version writers stamp on new objects.
FORMAT_VERSION = FORMAT_V2
#: Every format version readers accept.
FORMAT_VERSIONS = (FORMAT_V1, FORMAT_V2)
KIND_BASE = "base"
KIND_ADAPTER = "adapter"
#: The kinds of safetensors objects (declared in their metadata).
KINDS = (KIND_BASE, KIND_ADAPTER)
#: The kind of a detached signature document (a JSON object, see :mod:`adapters_store.signatures`).
KIND_SIGNATURE = "signature"
#: Every kind of object a store holds.
OBJECT_KINDS = (KIND_BASE, KIND_ADAPTER, KIND_SIGNATURE)
#: The only tensor dtype allowed in either kind.
DTYPE = "F32"

_POLICY_NET = "mlp_extractor.policy_net"
_VALUE_NET = "mlp_extractor.value_net"


@dataclass(frozen=True)
class ParsedObject:
    """An object parsed once: its bytes, digest, metadata and tensors, and whether it was validated.

    :func:`parse_object` makes one; :func:`validate_base` and :func:`validate_adapter` continue
    from it (not parsing again) and return it validated. Every step of an adapter's way in
    takes it: ``Store.add_adapter``, the trust check and the serving side's adapter cache.

    :ivar kind: ``"base"`` or ``"adapter"``.
    :ivar meta: the decoded ``policylib.meta`` JSON object, as stored.
    :ivar tensors: tensor name -> :class:`TensorInfo` ``(dtype, shape, (start, end))``.
    :ivar metadata: the raw ``__metadata__`` string map.
    :ivar data_offset: absolute offset of the data section (``8 + N``).
    :ivar size: total size in bytes.
    :ivar version: the declared format version (one of :data:`FORMAT_VERSIONS`).
    :ivar data: the file's bytes.
    :ivar source: the name its messages use (a file name, a digest).
    :ivar base_meta: the meta of the base it was validated against (``None``: not validated; a base's own).
    """

    kind: str
    meta: dict[str, Any]
    tensors: dict[str, TensorInfo]
    metadata: dict[str, str] = field(default_factory=dict)
    data_offset: int = 0
    size: int = 0
    version: str = FORMAT_VERSION
    data: bytes = field(default=b"", repr=False, compare=False)
    source: str | None = field(default=None, compare=False)
    base_meta: Mapping[str, Any] | None = field(default=None, repr=False, compare=False)
    _digest: list[Digest] = field(default_factory=list, repr=False, compare=False)

    @property
    def digest(self) -> Digest:
        """The ``sha256:`` digest of :attr:`data` (hashed once, when first asked)."""
        if not self._digest:
            self._digest.append(digest_of(self.data))
        return self._digest[0]

    @property
    def lora_config(self) -> dict[str, Any]:
        """An adapter's LoRA settings ``{"r", "lora_alpha", "target_modules"}`` (see :func:`lora_config`).

        :raises BadMetadata: the object is not an adapter, or its settings are invalid.
        """
        if self.kind != KIND_ADAPTER:
            raise BadMetadata(f"a {self.kind} has no LoRA settings")
        return lora_config(self.meta)

    def arrays(self) -> dict[str, np.ndarray]:
        """The tensors as read-only NumPy arrays over :attr:`data` (no copy, no second parse)."""
        out = {}
        for name, info in self.tensors.items():
            start = self.data_offset + info.offsets[0]
            count = (info.offsets[1] - info.offsets[0]) // 4
            out[name] = np.frombuffer(self.data, "<f4", count, start).reshape(info.shape)
        return out


# --------------------------------------------------------------------------- expected tensor sets


def linear_layer_shapes(base_meta: Mapping[str, Any], actor_only: bool = False) -> dict[str, tuple[int, int]]:
    """Return the Linear modules of a base and their ``(out_features, in_features)``.

    :param base_meta: a base meta object (``obs_dim``, ``act_dim``, ``net_arch``).
    :param actor_only: omit the critic modules (``mlp_extractor.value_net.*``, ``value_net``).
    :return: module name -> (out, in), in a stable order (policy net, value net,
        ``action_net``, ``value_net``).
    """
    obs_dim = int(base_meta["obs_dim"])
    act_dim = int(base_meta["act_dim"])
    pi = [int(x) for x in base_meta["net_arch"]["pi"]]
    vf = [int(x) for x in base_meta["net_arch"]["vf"]]
    out: dict[str, tuple[int, int]] = {}
    prev = obs_dim
    for i, h in enumerate(pi):
        out[f"{_POLICY_NET}.{2 * i}"] = (h, prev)
        prev = h
    if not actor_only:
        prev = obs_dim
        for i, h in enumerate(vf):
            out[f"{_VALUE_NET}.{2 * i}"] = (h, prev)
            prev = h
    out["action_net"] = (act_dim, pi[-1])
    if not actor_only:
        out["value_net"] = (1, vf[-1])
    return out


def _common_tensors(obs_dim: int, act_dim: int) -> dict[str, tuple[int, ...]]:
    return {"log_std": (act_dim,), "obs_rms.mean": (obs_dim,), "obs_rms.var": (obs_dim,)}


def _base_layers(base_meta: Mapping[str, Any]) -> dict[str, tuple[int, int]]:
    return linear_layer_shapes(base_meta, actor_only=bool(base_meta.get("actor_only", False)))


def expected_base_tensors(meta: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Return the exact tensor set (name -> shape) of a base with this meta.

    :raises BadMetadata: if ``meta`` does not follow the base schema.
    """
    check_base_meta(meta)
    out: dict[str, tuple[int, ...]] = {}
    for name, (o, i) in _base_layers(meta).items():
        out[f"{name}.weight"] = (o, i)
        out[f"{name}.bias"] = (o,)
    out.update(_common_tensors(int(meta["obs_dim"]), int(meta["act_dim"])))
    return out


def expected_adapter_tensors(meta: Mapping[str, Any], base_meta: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Return the exact tensor set (name -> shape) of an adapter on a given base.

    For each target module ``t`` with base weight shape ``(out, in)``: ``t.lora_A``
    ``(r, in)`` and ``t.lora_B`` ``(out, r)``; plus ``log_std``
    ``(act_dim,)``, ``obs_rms.mean`` and ``obs_rms.var`` ``(obs_dim,)``.

    :param meta: the adapter meta, format version 1 or 2.
    :param base_meta: the meta of its base.
    :raises BadMetadata: if either meta does not follow its schema.
    :raises IncompatibleAdapter: if a target is not a Linear layer of the base.
    """
    check_adapter_meta(meta)
    check_base_meta(base_meta)
    layers = _base_layers(base_meta)
    cfg = lora_config(meta)
    r = cfg["r"]
    out: dict[str, tuple[int, ...]] = {}
    for t in cfg["target_modules"]:
        if t not in layers:
            raise IncompatibleAdapter(
                f"adapter targets module {t!r}, which the base does not have (base Linear layers: {sorted(layers)})"
            )
        o, i = layers[t]
        out[f"{t}.lora_A"] = (r, i)
        out[f"{t}.lora_B"] = (o, r)
    out.update(_common_tensors(int(base_meta["obs_dim"]), int(base_meta["act_dim"])))
    return out


def make_metadata(kind: str, meta: Mapping[str, Any], *, version: str | None = None) -> dict[str, str]:
    """Build the ``__metadata__`` map for an object of ``kind`` with ``meta``.

    Pass the result as ``metadata=`` to ``safetensors.numpy.save`` /
    ``safetensors.torch.save_file``.  Build a version 2 adapter meta with
    :func:`adapter_meta_v2`.

    :param kind: ``"base"`` or ``"adapter"``.
    :param meta: the meta object (not validated here).
    :param version: the format version to stamp; by default :data:`FORMAT_VERSION` for a
        base, and for an adapter the version its meta's layout belongs to (``"2"`` with a
        ``lora_config`` key, ``"1"`` with the flat keys).
    :return: the string map.
    :raises ValueError: if ``kind`` or ``version`` is unknown or ``meta`` holds NaN/Infinity.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {KINDS}")
    if version is None:
        version = adapter_meta_version(meta) if kind == KIND_ADAPTER else FORMAT_VERSION
    if version not in FORMAT_VERSIONS:
        raise ValueError(f"unknown format version {version!r}; expected one of {FORMAT_VERSIONS}")
    return {
        KIND_KEY: kind,
        VERSION_KEY: version,
        META_KEY: json.dumps(dict(meta), sort_keys=True, allow_nan=False, separators=(",", ":")),
    }


# --------------------------------------------------------------------------- parsing


def parse_object(
    data: bytes | bytearray | memoryview, *, source: str | None = None, digest: str | None = None
) -> ParsedObject:
    """Parse a store object: safetensors header, policylib metadata, F32 dtypes.

    Does not check the tensor set, shapes or values (see :func:`validate_base`,
    :func:`validate_adapter`).

    :param data: the file bytes.
    :param source: file name or digest for error messages.
    :param digest: the bytes' digest when the caller knows it (a verified store read).
    :return: the :class:`ParsedObject`.
    :raises InvalidObject: (a subclass) on any problem.
    """
    w = where(source)
    data = data if isinstance(data, bytes) else bytes(data)
    tensors, metadata, data_offset = read_header(data, source=source)
    for key in (KIND_KEY, VERSION_KEY, META_KEY):
        if key not in metadata:
            raise BadMetadata(f"{w}missing metadata key {key!r} in safetensors __metadata__")
    kind = metadata[KIND_KEY]
    if kind not in KINDS:
        raise BadMetadata(f"{w}unknown kind {kind!r} in metadata key {KIND_KEY!r} (expected 'base' or 'adapter')")
    version = metadata[VERSION_KEY]
    if version not in FORMAT_VERSIONS:
        raise BadMetadata(
            f"{w}unsupported format version {version!r} in {VERSION_KEY!r} (supported: {', '.join(FORMAT_VERSIONS)})"
        )
    try:
        meta = strict_json(metadata[META_KEY])
    except ValueError as e:
        raise BadMetadata(f"{w}metadata key {META_KEY!r} is not well-formed JSON ({e})") from None
    if not isinstance(meta, dict):
        raise BadMetadata(f"{w}metadata key {META_KEY!r} must hold a JSON object")
    for name, info in tensors.items():
        if info.dtype != DTYPE:
            raise BadTensor(f"{w}tensor {name!r} has wrong dtype {info.dtype}, expected {DTYPE}")
    return ParsedObject(
        kind=kind,
        meta=meta,
        tensors=tensors,
        metadata=metadata,
        data_offset=data_offset,
        size=len(data),
        version=version,
        data=data,
        source=source,
        _digest=[Digest(digest)] if digest is not None else [],
    )


def _parsed(obj: bytes | bytearray | memoryview | ParsedObject, source: str | None) -> tuple[ParsedObject, str | None]:
    """``obj`` parsed (once: a :class:`ParsedObject` is taken as it is), and the source its messages name."""
    if isinstance(obj, ParsedObject):
        return obj, source if source is not None else obj.source
    return parse_object(obj, source=source), source


def _check_tensor_names(parsed: ParsedObject, expected: Mapping[str, tuple[int, ...]], w: str) -> None:
    actual = set(parsed.tensors)
    unknown = sorted(actual - set(expected))
    if unknown:
        raise BadTensor(f"{w}unknown tensor name(s) {unknown} for this {parsed.kind} (allowed: {sorted(expected)})")
    missing = sorted(set(expected) - actual)
    if missing:
        raise BadTensor(f"{w}missing tensor(s) {missing} for this {parsed.kind}")


def validate_base(data: bytes | bytearray | memoryview | ParsedObject, *, source: str | None = None) -> ParsedObject:
    """Fully validate a base policy file.

    :param data: the file bytes, or the object :func:`parse_object` made of them.
    :param source: file name or digest for error messages.
    :return: the :class:`ParsedObject`.
    :raises InvalidObject: (a subclass) on any problem, including a wrong kind.
    """
    parsed, source = _parsed(data, source)
    w = where(source)
    if parsed.kind != KIND_BASE:
        raise BadMetadata(f"{w}wrong kind: expected a base, got {parsed.kind!r}")
    check_base_meta(parsed.meta, source=source)
    expected = expected_base_tensors(parsed.meta)
    _check_tensor_names(parsed, expected, w)
    for name, shape in expected.items():
        got = parsed.tensors[name].shape
        if got != shape:
            raise BadTensor(f"{w}tensor {name!r} has wrong shape {fmt_shape(got)}, expected {fmt_shape(shape)}")
    check_values(parsed.data, parsed.tensors, parsed.data_offset, w)
    return replace(parsed, base_meta=parsed.meta)


def _base_meta_from(
    base: bytes | bytearray | memoryview | ParsedObject | Mapping[str, Any], adapter_meta: Mapping[str, Any], w: str
) -> dict[str, Any]:
    if isinstance(base, ParsedObject):
        if base.kind != KIND_BASE:
            raise IncompatibleAdapter(f"{w}the given base is a {base.kind!r}, not a base")
        return base.meta
    if isinstance(base, (bytes, bytearray, memoryview)):
        got = digest_of(base)
        if got != adapter_meta["base_digest"]:
            raise IncompatibleAdapter(
                f"{w}adapter was trained on base {adapter_meta['base_digest']} but the given base is {got}"
            )
        try:
            return validate_base(base, source=f"base {got.short}").meta
        except InvalidObject as e:
            raise IncompatibleAdapter(f"{w}the given base is not a valid base: {e}") from None
    if isinstance(base, Mapping):
        try:
            check_base_meta(base)
        except BadMetadata as e:
            raise IncompatibleAdapter(f"{w}the given base meta is not valid: {e}") from None
        return dict(base)
    raise TypeError(f"base must be bytes, a ParsedObject or a meta mapping, got {type(base).__name__}")


def _check_adapter_shapes(parsed: ParsedObject, base_meta: Mapping[str, Any], cfg: Mapping[str, Any], w: str) -> None:
    """Check an adapter's tensor names and shapes against its base."""
    meta = parsed.meta
    layers = _base_layers(base_meta)
    for t in cfg["target_modules"]:
        if t not in layers:
            raise IncompatibleAdapter(
                f"{w}adapter targets module {t!r}, which base {meta['base_digest']} does not have "
                f"(its Linear layers: {list(layers)})"
            )
    expected = expected_adapter_tensors(meta, base_meta)
    _check_tensor_names(parsed, expected, w)
    r = cfg["r"]
    for name, shape in expected.items():
        got = parsed.tensors[name].shape
        if got == shape:
            continue
        if len(got) != len(shape):
            raise BadTensor(f"{w}tensor {name!r} has wrong shape {fmt_shape(got)}, expected {fmt_shape(shape)}")
        if name.endswith(".lora_A") and got[0] != r or name.endswith(".lora_B") and got[1] != r:
            raise BadTensor(
                f"{w}tensor {name!r} has wrong shape {fmt_shape(got)}: does not match r={r} "
                f"(expected {fmt_shape(shape)})"
            )
        raise IncompatibleAdapter(
            f"{w}adapter dims do not match base {meta['base_digest']}: tensor {name!r} has shape "
            f"{fmt_shape(got)}, the base needs {fmt_shape(shape)}"
        )


def validate_adapter(
    data: bytes | bytearray | memoryview | ParsedObject,
    base_meta_or_bytes: bytes | bytearray | memoryview | ParsedObject | Mapping[str, Any],
    *,
    source: str | None = None,
) -> ParsedObject:
    """Fully validate an adapter file (format version 1 or 2) against its base.

    :param data: the adapter file bytes, or the object :func:`parse_object` made of them.
    :param base_meta_or_bytes: the base as bytes (checked against the adapter's
        ``base_digest`` and validated), as a validated :class:`ParsedObject`, or
        as its meta mapping.
    :param source: file name or digest for error messages.
    :return: the adapter's :class:`ParsedObject`, validated (its :attr:`~ParsedObject.base_meta`
        is the base's); its LoRA settings are :attr:`ParsedObject.lora_config`.
    :raises InvalidObject: (a subclass) for problems of the adapter itself.
    :raises IncompatibleAdapter: wrong base, target not in the base, or tensor
        dimensions that do not match the base.
    """
    parsed, source = _parsed(data, source)
    w = where(source)
    if parsed.kind != KIND_ADAPTER:
        raise BadMetadata(f"{w}wrong kind: expected an adapter, got {parsed.kind!r}")
    check_adapter_meta(parsed.meta, source=source, version=parsed.version)
    cfg = lora_config(parsed.meta, source=source)
    base_meta = _base_meta_from(base_meta_or_bytes, parsed.meta, w)
    _check_adapter_shapes(parsed, base_meta, cfg, w)
    check_values(parsed.data, parsed.tensors, parsed.data_offset, w)
    return replace(parsed, base_meta=base_meta)


def upgrade_adapter(data: bytes | bytearray | memoryview, *, source: str | None = None) -> bytes:
    """Return a format version 2 copy of an adapter file (a version 2 file comes back as it is).

    Only the header changes: the meta gets the version 2 layout
    (:func:`upgrade_adapter_meta`) and the version stamp says ``"2"``; the tensor data
    section is copied byte for byte, so the adapter computes exactly what it did.

    :param data: the adapter file bytes (format version 1 or 2).
    :param source: file name or digest for error messages.
    :return: the version 2 file bytes.
    :raises InvalidObject: (a subclass) ``data`` is not a well-formed adapter.
    """
    parsed = parse_object(data, source=source)
    if parsed.kind != KIND_ADAPTER:
        raise BadMetadata(f"{where(source)}wrong kind: expected an adapter, got {parsed.kind!r}")
    if parsed.version == FORMAT_V2:
        return bytes(data)
    metadata = {**parsed.metadata, **make_metadata(KIND_ADAPTER, upgrade_adapter_meta(parsed.meta))}
    entries = {
        n: {"dtype": t.dtype, "shape": list(t.shape), "data_offsets": list(t.offsets)}
        for n, t in parsed.tensors.items()
    }
    header = json.dumps({"__metadata__": metadata, **entries}, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)  # safetensors aligns the data section to 8 bytes
    return struct.pack("<Q", len(header)) + header + bytes(data[parsed.data_offset :])
