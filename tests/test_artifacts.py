"""File formats: round trips, and every bad-file error is a clear typed error."""

import json
import struct

import numpy as np
import pytest

from policylib.errors import AdapterError, IncompatibleAdapterError
from policylib.files.artifacts import build_policy, load_adapter, load_base, load_policy
from policylib.train.evaluate import make_actor


@pytest.fixture(scope="module")
def files(tiny_base, tiny_adapter):
    return {
        "base": tiny_base / "base.safetensors",
        "adapter": tiny_adapter / "adapter.safetensors",
        "actor": tiny_adapter / "adapter.actor.safetensors",
    }


def _obs(n=20, seed=0):
    from policylib.train.envs import make_env

    env = make_env("drawer-open-v3", seed)
    out = [env.reset()[0]]
    for _ in range(n - 1):
        out.append(env.step(env.action_space.sample())[0])
    return np.stack(out)


def test_base_roundtrip_reproduces_actions_bitwise(files, tmp_path):
    from policylib.files.artifacts import save_base

    b = load_base(files["base"])
    pol = build_policy(b)
    d2 = save_base(
        tmp_path / "again.safetensors",
        pol,
        b.obs_norm,
        {k: v for k, v in b.meta.items() if k not in ("obs_dim", "act_dim")},
    )
    b2 = load_base(tmp_path / "again.safetensors")
    assert d2 == b2.digest
    a1, a2 = make_actor(pol, b.obs_norm), make_actor(build_policy(b2), b2.obs_norm)
    for o in _obs():
        assert np.array_equal(a1(o), a2(o))


def test_adapter_full_and_actor_only_agree(files):
    b = load_base(files["base"])
    full, actor = load_adapter(files["adapter"], b), load_adapter(files["actor"], b)
    assert full.meta["actor_only"] is False and actor.meta["actor_only"] is True
    assert all("value_net" not in t for t in actor.lora_config.target_modules)
    assert full.lora_config.actor_only() == actor.lora_config
    assert files["actor"].stat().st_size < files["adapter"].stat().st_size
    a1 = make_actor(build_policy(b, full), full.obs_norm)
    a2 = make_actor(build_policy(b, actor), actor.obs_norm)
    for o in _obs():
        assert np.array_equal(a1(o), a2(o))


def test_actor_matches_sb3_predict(files):
    b = load_base(files["base"])
    a = load_adapter(files["adapter"], b)
    pol = build_policy(b, a)
    act = make_actor(pol, a.obs_norm)
    obs = _obs()
    ref, _ = pol.predict(a.obs_norm.normalize(obs.astype(np.float32)), deterministic=True)
    np.testing.assert_allclose(np.stack([act(o) for o in obs]), ref, atol=1e-5)


def test_adapter_metadata(files, tiny_base):
    b = load_base(files["base"])
    a = load_adapter(files["adapter"], b)
    cfg = a.lora_config
    assert cfg.r == 4 and cfg.lora_alpha == 4.0 and cfg.scaling == 1.0
    assert a.base_digest == b.digest and a.task == "drawer-open-v3"
    assert a.meta["lora_config"] == cfg.to_meta() and "rank" not in a.meta  # format version 2
    for key in ("timesteps", "eval_success", "seed"):
        assert key in a.meta


def test_adapter_on_other_base_is_rejected(files, tmp_path):
    from policylib.files.artifacts import save_base

    b = load_base(files["base"])
    other = tmp_path / "other.safetensors"
    save_base(other, build_policy(b), b.obs_norm, {"task": "x", "note": "different bytes"})
    with pytest.raises(IncompatibleAdapterError, match="trained on base sha256:"):
        load_adapter(files["adapter"], load_base(other))


def test_not_safetensors(tmp_path):
    p = tmp_path / "junk.safetensors"
    p.write_bytes(b"this is not a safetensors file at all")
    with pytest.raises(AdapterError, match="junk.safetensors"):
        load_base(p)


def test_truncated(files, tmp_path):
    data = files["base"].read_bytes()
    p = tmp_path / "trunc.safetensors"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(AdapterError, match="trunc.safetensors"):
        load_base(p)


def test_corrupt_header(files, tmp_path):
    data = bytearray(files["base"].read_bytes())
    (n,) = struct.unpack("<Q", data[:8])
    data[8 + n // 2] = ord("{")
    p = tmp_path / "corrupt.safetensors"
    p.write_bytes(bytes(data))
    with pytest.raises(AdapterError):
        load_base(p)


def test_nan_values_rejected(files, tmp_path):
    from safetensors.numpy import load, save

    raw = files["base"].read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    t = load(raw)
    t["action_net.bias"] = t["action_net.bias"].copy()
    t["action_net.bias"][0] = np.nan
    p = tmp_path / "nan.safetensors"
    p.write_bytes(save(t, metadata=header["__metadata__"]))
    with pytest.raises(AdapterError, match="(?i)finite|nan"):
        load_base(p)


def test_missing_file():
    with pytest.raises(AdapterError, match="not found"):
        load_base("/nonexistent/base.safetensors")


def test_adapter_given_as_base(files):
    with pytest.raises(AdapterError):
        load_base(files["adapter"])
    with pytest.raises(AdapterError, match="pass --base"):
        load_policy(files["adapter"])


def test_the_older_name_of_the_adapter_error_still_catches_it():
    from policylib.errors import ArtifactError

    with pytest.raises(ArtifactError, match="older name"):
        raise AdapterError("older name")
    assert AdapterError.code == "corrupt_adapter"
