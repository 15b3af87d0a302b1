import pydantic
import pytest
import torch
import torch.nn as nn

from policylib.errors import AdapterError, ConfigError
from policylib.lora.config import LoraConfig, record_r
from policylib.lora.layer import LoRALinear, inject_lora, lora_layers
from policylib.spec import HEAD_TARGETS, PAPER_LORA_TARGETS


def _mlp():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(39, 400), nn.Tanh(), nn.Linear(400, 400), nn.Tanh(), nn.Linear(400, 4))


def test_fresh_adapter_is_exact_noop():
    base = _mlp()
    x = torch.randn(32, 39)
    ref = base(x).detach().clone()
    inject_lora(base, ["0", "2", "4"], r=8)
    assert torch.equal(base(x), ref)


def test_scaling_default_alpha_is_r_and_paper_formula():
    layer = LoRALinear(nn.Linear(5, 3), r=4)
    assert layer.scaling == 1.0
    nn.init.normal_(layer.lora_B)
    x = torch.randn(7, 5)
    expected = layer.base_layer(x) + (x @ layer.lora_A.T) @ layer.lora_B.T
    torch.testing.assert_close(layer(x), expected)
    assert LoRALinear(nn.Linear(5, 3), r=4, lora_alpha=8).scaling == 2.0


def test_merge_agrees_with_the_unmerged_layers():
    model = _mlp()
    inject_lora(model, ["0", "2", "4"], r=4, lora_alpha=8)
    for layer in lora_layers(model).values():
        nn.init.normal_(layer.lora_B, std=0.05)
    x = torch.randn(64, 39)
    unmerged = model(x).detach()
    w0 = model[0].base_layer.weight.detach().clone()
    for layer in lora_layers(model).values():
        layer.merge()
    torch.testing.assert_close(model(x).detach(), unmerged, atol=1e-5, rtol=0)
    torch.testing.assert_close(model[0].base_layer.weight, w0 + model[0].delta_weight(), atol=1e-6, rtol=0)
    with pytest.raises(RuntimeError, match="already merged"):
        model[0].merge()


def test_base_frozen_lora_trainable():
    layer = LoRALinear(nn.Linear(5, 3), r=2)
    assert not layer.base_layer.weight.requires_grad and not layer.base_layer.bias.requires_grad
    assert layer.lora_A.requires_grad and layer.lora_B.requires_grad
    assert torch.count_nonzero(layer.lora_B) == 0


@pytest.mark.parametrize("r", [0, -1, 1.5, "8", True, None])
def test_bad_r(r):
    with pytest.raises(ConfigError, match="LoRA r must be a positive integer"):
        LoRALinear(nn.Linear(5, 3), r=r)


@pytest.mark.parametrize("alpha", [0, -2.0, float("nan"), float("inf")])
def test_bad_alpha(alpha):
    with pytest.raises(ConfigError, match="lora_alpha must be a positive number"):
        LoRALinear(nn.Linear(5, 3), r=2, lora_alpha=alpha)


def test_inject_validates_everything_before_mutating():
    model = _mlp()
    before = [type(m) for m in model]
    with pytest.raises(ConfigError, match="not found"):
        inject_lora(model, ["0", "nope"], r=2)
    with pytest.raises(ConfigError, match="not nn.Linear"):
        inject_lora(model, ["0", "1"], r=2)
    with pytest.raises(ConfigError, match="duplicate"):
        inject_lora(model, ["0", "0"], r=2)
    with pytest.raises(ConfigError, match="lora_alpha"):
        inject_lora(model, ["0", "2"], r=2, lora_alpha=-1)
    assert [type(m) for m in model] == before  # nothing was replaced
    with pytest.raises(ConfigError, match="at least one"):
        inject_lora(model, [], r=2)


def test_inference_snapshot_matches_and_leaves_base_untouched():
    model = _mlp()
    inject_lora(model, ["0", "2", "4"], r=4)
    for layer in lora_layers(model).values():
        nn.init.normal_(layer.lora_B, std=0.05)
    x = torch.randn(16, 39)
    ref = model(x).detach()
    w0 = model[2].base_layer.weight.detach().clone()
    for layer in lora_layers(model).values():
        layer.freeze_inference()
    with torch.no_grad():
        torch.testing.assert_close(model(x), ref, atol=1e-5, rtol=0)
    # with grad enabled the snapshot is ignored: a stale snapshot can never leak into training
    nn.init.normal_(model[2].lora_B, std=0.05)
    y = model(x)
    assert y.requires_grad
    assert not torch.allclose(y.detach(), ref, atol=1e-5)
    assert torch.equal(model[2].base_layer.weight, w0)
    for layer in lora_layers(model).values():
        layer.release_inference()
    with torch.no_grad():
        torch.testing.assert_close(model(x), y.detach())


# -- LoraConfig ---------------------------------------------------------------------------
def test_lora_config_defaults_and_meta_round_trip():
    cfg = LoraConfig(r=4)
    assert cfg.lora_alpha == 4.0 and cfg.scaling == 1.0 and cfg.target_modules == PAPER_LORA_TARGETS
    assert LoraConfig(r=4, lora_alpha=8).scaling == 2.0
    meta = cfg.to_meta()
    assert meta == {"r": 4, "lora_alpha": 4.0, "target_modules": list(PAPER_LORA_TARGETS)}
    assert LoraConfig.from_meta({"lora_config": meta}) == cfg  # format version 2
    v1 = {"rank": 4, "lora_alpha": 4.0, "targets": list(PAPER_LORA_TARGETS)}  # format version 1 stays readable
    assert LoraConfig.from_meta(v1) == cfg
    assert LoraConfig.model_validate(meta) == cfg
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        cfg.r = 8


def test_lora_config_actor_only_drops_the_critic():
    cfg = LoraConfig(r=2, target_modules=PAPER_LORA_TARGETS + HEAD_TARGETS)
    assert cfg.actor_only().target_modules == (*PAPER_LORA_TARGETS[:3], "action_net")
    with pytest.raises(ConfigError, match="actor-only adapter needs an actor target"):
        LoraConfig(r=2, target_modules=["value_net"]).actor_only()


@pytest.mark.parametrize(
    "settings,match",
    [
        ({"r": 0}, "LoRA r must be a positive integer, got 0"),
        ({"r": "8"}, "LoRA r must be a positive integer, got '8'"),
        ({"r": True}, "LoRA r must be a positive integer, got True"),
        ({}, "LoRA r must be a positive integer, got None"),
        ({"r": 2, "lora_alpha": -1.0}, "lora_alpha must be a positive number, got -1.0"),
        ({"r": 2, "lora_alpha": float("nan")}, "lora_alpha must be a positive number"),
        ({"r": 2, "target_modules": ["foo"]}, r"invalid LoRA target_modules \['foo'\]: unknown module name"),
        ({"r": 2, "target_modules": []}, "at least one target module"),
        ({"r": 2, "target_modules": "action_net"}, "must be a list of module names"),
        ({"r": 2, "target_modules": ["action_net", "action_net"]}, "duplicate LoRA target_modules"),
        ({"r": 2, "rank": 2}, "invalid LoRA config: rank: Extra inputs are not permitted"),
    ],
)
def test_lora_config_rejects(settings, match):
    with pytest.raises(ConfigError, match=match):
        LoraConfig(**settings)
    with pytest.raises(ConfigError, match=match):
        LoraConfig.model_validate(settings)


def test_record_r_reads_records_of_every_age():
    new = {"mode": "lora", "r": 4, "lora_config": {"r": 4, "lora_alpha": 4.0}}
    nested = {"mode": "lora", "config": {"lora_config": {"r": 2}}}
    flat, flat_in_config = {"mode": "lora", "rank": 8}, {"mode": "lora", "config": {"rank": 1}}
    assert [record_r(r) for r in (new, {"r": 4}, nested, flat, flat_in_config)] == [4, 4, 2, 8, 1]
    assert record_r({"mode": "full", "r": None, "lora_config": None}) is None
    assert record_r({"mode": "full", "config": {"rank": None}}) is None


def test_lora_config_from_bad_meta():
    with pytest.raises(AdapterError, match="adapter metadata: .*lora_config.r"):
        LoraConfig.from_meta({"lora_config": {"r": 0, "lora_alpha": 1.0, "target_modules": ["action_net"]}})
    with pytest.raises(AdapterError, match="adapter metadata: .*'targets'"):
        LoraConfig.from_meta({"rank": 2, "lora_alpha": 1.0})
