"""Interop with Hugging Face PEFT: an adapter as a PEFT LoRA directory, and back.

:func:`export_peft` writes a directory that ``peft.PeftModel.from_pretrained`` loads onto the
SB3 policy of ``policylib export --base`` (the ``ActorCriticPolicy`` of ``PPO.load``)::

    DIR/adapter_config.json          PEFT's LoraConfig: r, lora_alpha, target_modules (SB3 module names)
    DIR/adapter_model.safetensors    base_model.model.<target>.lora_A.weight / .lora_B.weight
    DIR/policylib_extras.safetensors the adapter's log_std and observation statistics (obs_rms.*),
                                     and the policylib adapter's own header
    DIR/README.md                    the model card (task, r, success, base digest, signature)
    DIR/adapter.sig                  the adapter's detached signature, when it has one

The LoRA layouts are the same (``lora_A``: ``r x in``, ``lora_B``: ``out x r``,
``scaling = lora_alpha / r``), so the weights are copied as they are. :func:`read_peft` turns
such a directory back into policylib adapter bytes: an unchanged export gives back the very
bytes (same digest, so its signature still covers it); changed weights give a new adapter
with the same metadata. A PEFT directory without the extras file takes ``log_std`` and the
observation statistics from the base. Neither direction imports ``peft``.
"""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from adapters_store import formats
from adapters_store.errors import StoreError
from adapters_store.fsio import atomic_write_bytes
from policylib.errors import AdapterError, ConfigError
from policylib.files.artifacts import (
    OBS_RMS_MEAN,
    OBS_RMS_VAR,
    AdapterArtifact,
    BaseArtifact,
    encode_object,
    load_tensors,
    tensor_bytes,
)
from policylib.lora.config import LoraConfig
from policylib.spec import is_critic
from policylib.stats import wilson_interval

logger = logging.getLogger(__name__)

PEFT_CONFIG = "adapter_config.json"
PEFT_WEIGHTS = "adapter_model.safetensors"
EXTRAS = "policylib_extras.safetensors"
CARD = "README.md"
SIGNATURE = "adapter.sig"
#: ``__metadata__`` key of the extras file holding the policylib adapter's safetensors header.
HEADER_KEY = "policylib.adapter_header"
_PREFIX = "base_model.model."
_EXTRA_TENSORS = ("log_std", OBS_RMS_MEAN, OBS_RMS_VAR)
#: PEFT settings whose non-default values change the computation: refused on import.
_UNSUPPORTED = {
    "use_rslora": False,
    "use_dora": False,
    "fan_in_fan_out": False,
    "bias": "none",
    "modules_to_save": None,
    "rank_pattern": {},
    "alpha_pattern": {},
}


def peft_key(target: str, which: str) -> str:
    """PEFT's name of a LoRA tensor: ``base_model.model.<target>.<lora_A|lora_B>.weight``."""
    return f"{_PREFIX}{target}.{which}.weight"


def peft_config(cfg: LoraConfig) -> dict[str, Any]:
    """The ``adapter_config.json`` of an adapter with ``cfg`` (a PEFT ``LoraConfig``, LoRA on ``nn.Linear``)."""
    return {
        "peft_type": "LORA",
        "task_type": None,
        "base_model_name_or_path": None,  # no hub name: the base is policylib_extras' and the card's base digest
        "r": cfg.r,
        "lora_alpha": cfg.lora_alpha,
        "target_modules": list(cfg.target_modules),
        "lora_dropout": 0.0,
        "init_lora_weights": True,
        "inference_mode": True,
        **_UNSUPPORTED,  # each at the value of plain LoRA
    }


def export_peft(adapter: AdapterArtifact, raw: bytes, out: Path, card: str, signature: bytes | None = None) -> Path:
    """Write ``adapter`` as a PEFT LoRA directory.

    :param adapter: the adapter, loaded and checked against its base.
    :param raw: the adapter file's bytes (their header is kept for :func:`read_peft`).
    :param out: the directory to write (created; files already there are replaced).
    :param card: the model card (``README.md``) text.
    :param signature: the adapter's detached signature document, copied as ``adapter.sig``.
    :raises AdapterError: ``out`` exists and is not a directory.
    :return: ``out``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise AdapterError(f"{out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    cfg = adapter.lora_config
    weights = {}
    for t in cfg.target_modules:
        weights[peft_key(t, "lora_A")] = adapter.tensors[f"{t}.lora_A"]
        weights[peft_key(t, "lora_B")] = adapter.tensors[f"{t}.lora_B"]
    atomic_write_bytes(out / PEFT_WEIGHTS, tensor_bytes(weights, {"format": "pt"}))
    (n,) = struct.unpack("<Q", raw[:8])
    header = raw[8 : 8 + n].decode("utf-8")
    extras = {k: adapter.tensors[k] for k in _EXTRA_TENSORS}
    atomic_write_bytes(out / EXTRAS, tensor_bytes(extras, {HEADER_KEY: header}))
    atomic_write_bytes(out / PEFT_CONFIG, (json.dumps(peft_config(cfg), indent=2) + "\n").encode())
    atomic_write_bytes(out / CARD, card.encode("utf-8"))
    if signature is not None:
        atomic_write_bytes(out / SIGNATURE, signature)
    elif (out / SIGNATURE).exists():
        (out / SIGNATURE).unlink()
    return out


# ---------------------------------------------------------------------------------------- import
def _read_config(d: Path) -> LoraConfig:
    p = d / PEFT_CONFIG
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise AdapterError(f"{d} is not a PEFT adapter directory: no {PEFT_CONFIG}") from None
    except (OSError, ValueError) as e:
        raise AdapterError(f"unreadable {p}: {e}") from None
    if not isinstance(doc, dict) or doc.get("peft_type") != "LORA":
        raise AdapterError(f"{p}: only PEFT LoRA adapters can be imported (peft_type {doc.get('peft_type')!r})")
    for key, plain in _UNSUPPORTED.items():
        if doc.get(key, plain) not in (plain, None, {}):
            raise AdapterError(f"{p}: {key}={doc[key]!r} is not supported (policylib's LoRA needs {key}={plain!r})")
    targets = doc.get("target_modules")
    try:
        return LoraConfig(r=doc.get("r"), lora_alpha=doc.get("lora_alpha"), target_modules=targets)
    except ConfigError as e:
        raise AdapterError(f"{p}: {e}") from None


def _load_tensors(p: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import SafetensorError

    try:
        data = p.read_bytes()
    except OSError as e:
        raise AdapterError(f"cannot read {p}: {e.strerror or e}") from None
    try:
        _, metadata, _ = formats.read_header(data, source=str(p))
        tensors = load_tensors(data)
    except (StoreError, SafetensorError) as e:
        raise AdapterError(f"{p}: not a safetensors file: {e}") from None
    return tensors, metadata


def _lora_tensors(d: Path, cfg: LoraConfig) -> dict[str, torch.Tensor]:
    weights, _ = _load_tensors(d / PEFT_WEIGHTS) if (d / PEFT_WEIGHTS).is_file() else (None, None)
    if weights is None:
        raise AdapterError(f"{d} is not a PEFT adapter directory: no {PEFT_WEIGHTS}")
    out: dict[str, torch.Tensor] = {}
    for t in cfg.target_modules:
        for which in ("lora_A", "lora_B"):
            key = peft_key(t, which)
            # PEFT saves without the adapter name; a ".default" inside the key is the same tensor.
            v = weights.get(key, weights.get(key.replace(f".{which}.", f".{which}.default.")))
            if v is None:
                raise AdapterError(f"{d / PEFT_WEIGHTS}: no tensor {key}")
            out[f"{t}.{which}"] = v.to(torch.float32)
    return out


def _exact_bytes(header: str, tensors: Mapping[str, torch.Tensor]) -> bytes | None:
    """The adapter rebuilt under its original header, or ``None`` if the tensors no longer fit it."""
    entries = {k: v for k, v in json.loads(header).items() if k != "__metadata__"}
    if set(entries) != set(tensors):
        return None
    parts = []
    for name, info in sorted(entries.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        t = tensors[name]
        if info.get("dtype") != formats.DTYPE or list(t.shape) != list(info["shape"]):
            return None
        parts.append(np.ascontiguousarray(t.detach().numpy(), dtype="<f4").tobytes())
    hb = header.encode("utf-8")
    return struct.pack("<Q", len(hb)) + hb + b"".join(parts)


def _fresh_meta(cfg: LoraConfig, base_digest: str, task: str, old: Mapping[str, Any], norm: Mapping[str, Any]) -> dict:
    keep = {k: v for k, v in old.items() if k in ("seed", "mode")}
    try:
        return formats.adapter_meta_v2(
            **cfg.to_meta(),
            base_digest=base_digest,
            actor_only=not any(is_critic(t) for t in cfg.target_modules),
            obs_norm=dict(norm),
            task=task,
            imported_from="peft",
            **keep,
        )
    except StoreError as e:
        raise AdapterError(f"the imported adapter's metadata is invalid: {e}") from None


def read_peft(directory: Path, base: BaseArtifact | None = None, task: str | None = None) -> bytes:
    """Policylib adapter bytes from a PEFT LoRA directory (the inverse of :func:`export_peft`).

    The result is not validated here: store it the way ``add-adapter`` stores a file.

    :param directory: the directory (``adapter_config.json``, ``adapter_model.safetensors``,
        and ``policylib_extras.safetensors`` when it was written by :func:`export_peft`).
    :param base: the base; needed when the directory has no extras file (its ``log_std`` and
        observation statistics are used, and its digest is the adapter's base).
    :param task: the task; needed without the extras file, else the exported adapter's task.
    :raises AdapterError: not a PEFT LoRA directory, unsupported settings, missing tensors,
        or no extras file and no ``base`` or ``task``.
    :return: the adapter file's bytes.
    """
    d = Path(directory)
    if not d.is_dir():
        raise AdapterError(f"not a directory: {d}")
    cfg = _read_config(d)
    lora = _lora_tensors(d, cfg)
    if (d / EXTRAS).is_file():
        extras, md = _load_tensors(d / EXTRAS)
        missing = [k for k in _EXTRA_TENSORS if k not in extras]
        if missing or HEADER_KEY not in md:
            raise AdapterError(f"{d / EXTRAS}: missing {missing or [HEADER_KEY]}")
        header = md[HEADER_KEY]
        tensors = {**lora, **{k: extras[k] for k in _EXTRA_TENSORS}}
        exact = _exact_bytes(header, tensors)
        try:
            old_md = json.loads(header).get("__metadata__", {})
            old = json.loads(old_md[formats.META_KEY])
        except (ValueError, KeyError, TypeError) as e:
            raise AdapterError(f"{d / EXTRAS}: unreadable adapter header: {e}") from None
        if exact is not None and (task is None or task == old.get("task")):
            return exact
        meta = _fresh_meta(cfg, old.get("base_digest", ""), task or old.get("task", ""), old, old.get("obs_norm", {}))
        return encode_object(tensors, formats.KIND_ADAPTER, meta)
    if base is None or task is None:
        raise AdapterError(
            f"{d} has no {EXTRAS} (log_std and observation statistics): give the task and a base to take them from"
        )
    norm = base.obs_norm
    tensors = {**lora, "log_std": base.tensors["log_std"], **norm.tensors()}
    logger.warning("%s has no %s: log_std and observation statistics come from base %s", d, EXTRAS, base.digest)
    return encode_object(tensors, formats.KIND_ADAPTER, _fresh_meta(cfg, base.digest, task, {}, norm.meta()))


# ---------------------------------------------------------------------------------------- model card
def _success_line(k: int, n: int, note: str = "") -> str:

    lo, hi = wilson_interval(k, n)
    return f"{k / n:.1%} ({k}/{n} episodes; 95% Wilson interval {lo:.1%}-{hi:.1%}){note}"


def model_card(
    adapter: AdapterArtifact, heldout: Mapping[str, Any] | None, signers: list[Mapping[str, str]], base_digest: str
) -> str:
    """The ``README.md`` of an exported directory.

    :param adapter: the adapter.
    :param heldout: its held-out evaluation (``episodes``, ``successes``, ``seeds``), if measured.
    :param signers: the statements of its signatures (``signer``, ``key_id``, ``time``).
    :param base_digest: its base's digest.
    :return: the card's Markdown text (a YAML front matter for the Hugging Face hub, then a table).
    """
    cfg, meta = adapter.lora_config, adapter.meta
    n = int(meta.get("eval_episodes") or 0)
    train = _success_line(round(float(meta["eval_success"]) * n), n) if n and "eval_success" in meta else "not recorded"
    if heldout and heldout.get("episodes"):
        held = _success_line(
            int(heldout["successes"]), int(heldout["episodes"]), f"; seeds {heldout.get('seeds', '?')}"
        )
    else:
        held = "not measured (`policylib eval --seed S` on seeds not used in training measures it)"
    sig = "; ".join(f"{s.get('signer')} ({s.get('key_id')}, {s.get('time')})" for s in signers) or "unsigned"
    rows = [
        ("task", f"Meta-World `{adapter.task}`"),
        ("r", str(cfg.r)),
        ("lora_alpha", f"{cfg.lora_alpha:g} (scaling {cfg.scaling:g})"),
        ("target_modules", ", ".join(f"`{t}`" for t in cfg.target_modules)),
        ("held-out success", held),
        ("success at the end of training", train),
        ("adapter digest", f"`{adapter.digest}`"),
        ("base digest", f"`{base_digest}`"),
        ("signature", sig + (f" (`{SIGNATURE}`)" if signers else "")),
    ]
    table = "\n".join(f"| {k} | {v} |" for k, v in rows)
    norm = adapter.obs_norm
    return f"""---
library_name: peft
tags: [policylib, lora, reinforcement-learning, meta-world, stable-baselines3]
---

# LoRA adapter for `{adapter.task}` (policylib)

A LoRA adapter of a stable-baselines3 PPO policy, in the PEFT layout.

| | |
|---|---|
{table}

## Use it

```python
from peft import PeftModel
from safetensors.torch import load_file
from stable_baselines3 import PPO

model = PPO.load("base.zip")  # from: policylib export --base BASE.safetensors --out base.zip
PeftModel.from_pretrained(model.policy, "THIS_DIR")  # LoRA goes into model.policy's actor layers
extras = load_file("THIS_DIR/{EXTRAS}")
obs = (obs - extras["obs_rms.mean"].numpy()) / (extras["obs_rms.var"].numpy() + {norm.epsilon:g}) ** 0.5
action, _ = model.policy.predict(obs.clip(-{norm.clip:g}, {norm.clip:g}), deterministic=True)  # this task's statistics
```

`{EXTRAS}` holds the task's observation statistics and `log_std`; `policylib import-peft THIS_DIR`
stores the adapter again, with the same checks as `policylib add-adapter`.
"""
