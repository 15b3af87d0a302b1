"""PEFT interop: `export --peft` loads with the real `peft` package onto `export`'s SB3 policy and
gives the same actions; `import-peft` goes back through add-adapter's checks."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from adapters_store import formats
from policylib.errors import AdapterError
from policylib.files.artifacts import load_adapter, load_base
from policylib.files.peft import EXTRAS, PEFT_CONFIG, PEFT_WEIGHTS, SIGNATURE, peft_key, read_peft
from tests.conftest import run_cli

TASK = "drawer-open-v3"


@pytest.fixture(scope="module")
def shipped(tmp_path_factory) -> Path:
    """The shipped base and drawer-open adapter as files (the adapter signed by alice), SB3 zips of
    the base alone and merged, and the adapter's PEFT export through the CLI."""
    from policylib.cli.trust import signature_path, write_signature
    from policylib.files.checks import sign_adapter_file
    from policylib.files.sb3 import export_sb3
    from policylib.library import open_library
    from policylib.train.hyperparams import load_hyperparams
    from policylib.trust.keys import generate_key

    d = tmp_path_factory.mktemp("peft")
    st = open_library(d / "store")
    (d / "base.safetensors").write_bytes(st.get(st.list_objects("base")[0]))
    (d / "a.safetensors").write_bytes(st.get(st.ref(TASK)))
    key, _ = generate_key("alice", d / "keys")
    adapter = formats.parse_object((d / "a.safetensors").read_bytes(), source="a")
    write_signature(signature_path(d / "a.safetensors"), sign_adapter_file(adapter, key)[0])
    b = load_base(d / "base.safetensors")
    kw = load_hyperparams(TASK).ppo_kwargs()
    export_sb3(b, d / "base.zip", ppo_kwargs=kw)
    export_sb3(b, d / "merged.zip", load_adapter(d / "a.safetensors", b), ppo_kwargs=kw)
    out = d / "peft"
    p = run_cli(
        "export",
        "--peft",
        "--base",
        str(d / "base.safetensors"),
        "--adapter",
        str(d / "a.safetensors"),
        "--out",
        str(out),
    )
    assert p.stdout.strip() == str(out)
    return d


def _sb3_actions(zip_path: Path, obs: np.ndarray, peft_dir: Path | None = None) -> np.ndarray:
    from stable_baselines3 import PPO

    model = PPO.load(zip_path, device="cpu")
    if peft_dir is not None:
        from peft import PeftModel

        PeftModel.from_pretrained(model.policy, str(peft_dir))
    return model.policy.predict(obs, deterministic=True)[0]


def test_peft_from_pretrained_gives_the_merged_export_actions(shipped):
    """The real peft package loads the directory onto `export --base`'s policy: the same actions as
    policylib's merged export (normalized with the adapter's own statistics)."""
    from safetensors.torch import load_file

    d = shipped
    for name in (PEFT_CONFIG, PEFT_WEIGHTS, EXTRAS, SIGNATURE, "README.md"):
        assert (d / "peft" / name).is_file(), name
    extras = load_file(d / "peft" / EXTRAS)
    rng = np.random.default_rng(0)
    raw = rng.normal(0, 1, (64, 39)).astype(np.float32)
    obs = np.clip((raw - extras["obs_rms.mean"].numpy()) / np.sqrt(extras["obs_rms.var"].numpy() + 1e-8), -10, 10)
    merged = _sb3_actions(d / "merged.zip", obs)
    with_peft = _sb3_actions(d / "base.zip", obs, d / "peft")
    without = _sb3_actions(d / "base.zip", obs)
    np.testing.assert_allclose(with_peft, merged, atol=1e-5)
    assert np.abs(without - merged).max() > 1e-3  # the adapter changes the actions: the comparison can fail


def test_model_card_names_task_r_success_base_and_signer(shipped):
    card = (shipped / "peft" / "README.md").read_text()
    b = load_base(shipped / "base.safetensors")
    a = load_adapter(shipped / "a.safetensors", b)
    assert f"`{TASK}`" in card and "| r | 8 |" in card
    assert "held-out success | 100.0% (200/200 episodes; 95% Wilson interval 98.1%-100.0%)" in card
    assert b.digest in card and a.digest in card
    assert "| signature | alice (ed25519:" in card
    cfg = json.loads((shipped / "peft" / PEFT_CONFIG).read_text())
    assert cfg["peft_type"] == "LORA" and cfg["r"] == 8 and cfg["target_modules"] == list(a.lora_config.target_modules)


def test_import_peft_gives_back_the_same_adapter_and_signature(shipped, tmp_path):
    store = str(tmp_path / "s")
    p = run_cli(
        "import-peft", str(shipped / "peft"), "--store", store, "--base", str(shipped / "base.safetensors"), "--json"
    )
    digest = json.loads(p.stdout)["digest"]
    assert digest == load_adapter(shipped / "a.safetensors", load_base(shipped / "base.safetensors")).digest
    show = json.loads(run_cli("adapters", "show", TASK, "--store", store, "--json").stdout)
    assert [s["signer"] for s in show["signatures"]] == ["alice"]


def test_import_peft_of_weights_changed_in_peft(shipped, tmp_path):
    """A directory PEFT itself saved, with changed weights: a new adapter with those weights; the old
    signature is not stored."""
    from peft import PeftModel
    from stable_baselines3 import PPO

    model = PPO.load(shipped / "base.zip", device="cpu")
    pm = PeftModel.from_pretrained(model.policy, str(shipped / "peft"), is_trainable=True)
    target = "mlp_extractor.policy_net.2"
    with torch.no_grad():
        pm.base_model.model.get_submodule(target).lora_B["default"].weight.mul_(0.5)
    out = tmp_path / "saved"
    pm.save_pretrained(str(out))
    for extra in (EXTRAS, SIGNATURE):
        shutil.copy(shipped / "peft" / extra, out / extra)
    store = str(tmp_path / "s")
    p = run_cli("import-peft", str(out), "--store", store, "--base", str(shipped / "base.safetensors"), "--json")
    assert "is not stored: the signature covers adapter" in p.stderr
    b = load_base(shipped / "base.safetensors")
    a0 = load_adapter(shipped / "a.safetensors", b)
    new = json.loads(p.stdout)["digest"]
    assert new != a0.digest
    run_cli("adapters", "export", new, "--out", str(tmp_path / "n.safetensors"), "--store", store)
    a1 = load_adapter(tmp_path / "n.safetensors", b)
    assert torch.equal(a1.tensors[f"{target}.lora_B"], a0.tensors[f"{target}.lora_B"] * 0.5)
    assert torch.equal(a1.tensors[f"{target}.lora_A"], a0.tensors[f"{target}.lora_A"])
    show = json.loads(run_cli("adapters", "show", TASK, "--store", store, "--json").stdout)
    assert show["signatures"] == []


def test_import_peft_without_extras_takes_the_base(shipped, tmp_path):
    d = tmp_path / "bare"
    shutil.copytree(shipped / "peft", d)
    (d / EXTRAS).unlink()
    b = load_base(shipped / "base.safetensors")
    with pytest.raises(AdapterError, match="has no policylib_extras.safetensors"):
        read_peft(d, b, None)
    data = read_peft(d, b, TASK)
    a = load_adapter(data, b)
    assert a.task == TASK and torch.equal(a.tensors["log_std"], b.tensors["log_std"])
    from adapters_store import Store

    st = Store(tmp_path / "s")
    st.add_base((shipped / "base.safetensors").read_bytes())
    assert st.get(st.add_adapter(data, TASK).digest) == data  # the store's own checks pass


def _edit(shipped: Path, tmp_path: Path, **config) -> Path:
    d = tmp_path / "edited"
    shutil.copytree(shipped / "peft", d)
    cfg = json.loads((d / PEFT_CONFIG).read_text())
    cfg.update(config)
    (d / PEFT_CONFIG).write_text(json.dumps(cfg))
    return d


def test_read_peft_refuses_what_it_cannot_turn_into_an_adapter(shipped, tmp_path):
    with pytest.raises(AdapterError, match="not a directory"):
        read_peft(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AdapterError, match="no adapter_config.json"):
        read_peft(tmp_path / "empty")
    with pytest.raises(AdapterError, match="use_dora=True is not supported"):
        read_peft(_edit(shipped, tmp_path / "1", use_dora=True))
    with pytest.raises(AdapterError, match="only PEFT LoRA adapters"):
        read_peft(_edit(shipped, tmp_path / "2", peft_type="IA3"))
    with pytest.raises(AdapterError, match="unknown module name"):
        read_peft(_edit(shipped, tmp_path / "3", target_modules=["action_net.x"]))
    with pytest.raises(AdapterError, match="no tensor base_model.model.mlp_extractor.value_net.0.lora_A.weight"):
        read_peft(_edit(shipped, tmp_path / "4", target_modules=["mlp_extractor.value_net.0"]))
    d = tmp_path / "5"
    shutil.copytree(shipped / "peft", d)
    (d / PEFT_WEIGHTS).write_bytes(b"not safetensors")
    with pytest.raises(AdapterError, match="not a safetensors file"):
        read_peft(d)


def test_import_peft_checks_like_add_adapter(shipped, tmp_path):
    """A rank the shapes do not carry fails the store's validation, as add-adapter would; nothing is stored."""
    from safetensors.torch import load_file, save_file

    d = tmp_path / "bad"
    shutil.copytree(shipped / "peft", d)
    w = load_file(d / PEFT_WEIGHTS)
    key = peft_key("mlp_extractor.policy_net.0", "lora_A")
    w[key] = torch.zeros(8, 38)
    save_file(w, d / PEFT_WEIGHTS)
    store = tmp_path / "s"
    p = run_cli("import-peft", str(d), "--store", str(store), "--base", str(shipped / "base.safetensors"), check=False)
    last = p.stderr.splitlines()[-1]
    assert p.returncode == 2 and last.startswith("error:"), p.stderr
    assert "'mlp_extractor.policy_net.0.lora_A' has shape (8, 38)" in last
    assert not (store / "refs" / TASK).exists()
    p = run_cli("import-peft", str(shipped / "peft"), "--task", "not-a-task", "--store", str(store), check=False)
    assert p.returncode == 2 and "not a Meta-World v3 task" in p.stderr, p.stderr
    p = run_cli(
        "export", "--peft", "--base", str(shipped / "base.safetensors"), "--out", str(tmp_path / "o"), check=False
    )
    assert p.returncode == 2 and p.stderr == "error: --peft exports an adapter: give --adapter\n"
