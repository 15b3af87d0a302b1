"""SB3 interop: export to a plain PPO zip that PPO.load runs; import back; exact round trips."""

import numpy as np
import pytest
import torch

from policylib.errors import AdapterError
from policylib.files.artifacts import build_policy, load_adapter, load_base
from tests.conftest import run_cli


def test_export_then_ppo_load_reproduces_actions(tiny_base, tiny_adapter, tmp_path):
    from stable_baselines3 import PPO

    base_f, ad_f = tiny_base / "base.safetensors", tiny_adapter / "adapter.safetensors"
    p = run_cli("export", "--base", str(base_f), "--adapter", str(ad_f), "--out", str(tmp_path / "model.zip"))
    zip_path, vn_path = p.stdout.split()
    model = PPO.load(zip_path, device="cpu")
    b = load_base(base_f)
    a = load_adapter(ad_f, b)
    ours = build_policy(b, a)
    obs = torch.randn(64, 39)
    with torch.no_grad():
        assert torch.equal(model.policy(obs, deterministic=True)[0], ours(obs, deterministic=True)[0])
        assert torch.equal(model.policy.predict_values(obs), ours.predict_values(obs))
    assert vn_path.endswith(".vecnormalize.pkl")

    # import the exported zip back: the merged weights come back bit for bit
    out = tmp_path / "imported.safetensors"
    run_cli("import-base", zip_path, "--vecnormalize", vn_path, "--out", str(out), "--task", "drawer-open-v3")
    imp = load_base(out)
    for k, v in ours.state_dict().items():
        assert torch.equal(imp.tensors[k], v), k
    np.testing.assert_array_equal(imp.obs_norm.mean, a.obs_norm.mean)
    np.testing.assert_array_equal(imp.obs_norm.var, a.obs_norm.var)


def test_import_bad_files(tmp_path):
    from policylib.files.sb3 import import_sb3

    with pytest.raises(AdapterError, match="not found"):
        import_sb3(tmp_path / "missing.zip", tmp_path / "o.safetensors")
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"PK not really")
    with pytest.raises(AdapterError, match="not a loadable SB3 PPO zip"):
        import_sb3(junk, tmp_path / "o.safetensors")
    p = run_cli("import-base", str(junk), "--out", str(tmp_path / "o.safetensors"), check=False)
    assert p.returncode == 2 and "not a loadable SB3 PPO zip" in p.stderr
