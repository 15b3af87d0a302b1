"""Bring your own policy: task families, bases on other spaces, any Gymnasium env, both families served.

The second family is the Pendulum example library (``examples/pendulum/library``): an SB3 PPO
base trained at g = 9.81 and imported with ``policylib import-base``, and LoRA adapters trained
with ``policylib finetune --env Pendulum-v1 --env-kwargs g=...``.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest

from adapters_store.errors import BadMetadata
from adapters_store.meta import check_base_meta
from policylib.errors import ConfigError, UnknownTaskError
from policylib.family import METAWORLD_V3, OPEN, BaseSpec, Box, TaskFamily, default_family, family_of, read_family
from policylib.serve import protocol as P
from policylib.spec import ACT_DIM, OBS_DIM

REPO = Path(__file__).resolve().parents[1]
PENDULUM = REPO / "examples" / "pendulum" / "library"
LISTING = json.loads((PENDULUM / "library.json").read_text())
PENDULUM_TASKS = ("pendulum-g6", "pendulum-g9.81", "pendulum-g12", "pendulum-g14")


def _meta(**extra):
    meta = {
        "obs_dim": 3,
        "act_dim": 1,
        "net_arch": {"pi": [8], "vf": [8]},
        "activation": "tanh",
        "obs_norm": {"count": 1.0, "clip": 10.0, "epsilon": 1e-8},
    }
    meta.update(extra)
    return meta


# --------------------------------------------------------------------------- families and base specs


def test_a_base_without_family_reads_as_metaworld_or_open():
    old = {"obs_dim": OBS_DIM, "act_dim": ACT_DIM, "action_space": {"low": [-1.0] * 4, "high": [1.0] * 4}}
    spec = BaseSpec.from_meta(old)
    assert spec.family is METAWORLD_V3 and len(spec.family.tasks) == 50
    assert spec.action.hold() == (0.0,) * ACT_DIM and spec.observation.low == (None,) * OBS_DIM
    assert family_of(_meta()) is METAWORLD_V3  # a base that declares no family: Meta-World's names
    assert default_family(3, 1) is OPEN and OPEN.knows("anything-at-all") and default_family(39, 4) is METAWORLD_V3


def test_family_did_you_mean_and_hold():
    fam = TaskFamily("pendulum-gravity", PENDULUM_TASKS)
    assert fam.check("pendulum-g12") == "pendulum-g12"
    with pytest.raises(UnknownTaskError, match=r"not a pendulum-gravity task; did you mean pendulum-g14, pendulum-g12"):
        fam.check("pendulum-g13")
    with pytest.raises(UnknownTaskError, match=r"not a Meta-World v3 task; did you mean reach-v3"):
        METAWORLD_V3.check("reach-v2")
    assert Box(3, (0.5, None, -2.0), (1.0, None, -1.0)).hold() == (0.5, 0.0, -1.0)


@pytest.mark.parametrize(
    "extra, match",
    [
        ({"family": {"tasks": ["a"]}}, "'family' in base meta must be an object with a non-empty 'name'"),
        ({"family": {"name": "f", "tasks": ["a/b"]}}, "family.tasks.*path separators"),
        ({"family": {"name": "f", "tasks": ["a", "a"]}}, "family.tasks' in base meta has duplicates"),
        ({"observation_space": {"shape": [4]}}, r"'observation_space.shape' in base meta must be \[3\]"),
        ({"action_space": {"low": [0.0, 1.0]}}, r"'action_space.low' in base meta must be a list of 1 finite"),
        ({"action_space": {"low": [1.0], "high": [0.0]}}, "low bound above its high bound"),
        ({"action_space": {"dtype": "int8"}}, "must be float32 or float64"),
    ],
)
def test_base_meta_spaces_and_family_are_checked(extra, match):
    check_base_meta(_meta(family={"name": "f", "tasks": ["a"]}, observation_space={"low": [None, -1.0, 0.0]}))
    with pytest.raises(BadMetadata, match=match):
        check_base_meta(_meta(**extra))


def test_read_family(tmp_path):
    assert read_family(REPO / "examples" / "pendulum" / "family.json").tasks == PENDULUM_TASKS
    (tmp_path / "bad.json").write_text('{"name": "x", "tasks": ["../x"]}')
    with pytest.raises(ConfigError, match="family file .*bad.json: invalid task name"):
        read_family(tmp_path / "bad.json")
    with pytest.raises(ConfigError, match="cannot read family file"):
        read_family(tmp_path / "missing.json")


# --------------------------------------------------------------------------- the wire at other sizes


def test_codec_reads_observations_and_actions_of_any_size():
    obs = np.array([0.5, -0.25, 3.0], np.float32)
    data = P.encode_act(obs)
    assert data.startswith(P.act_fast_prefix(3)) and P.act_fast_prefix(OBS_DIM) == P.ACT_FAST_PREFIX
    fast, seq, task = P.decode_act(data, 3)
    assert not fast.flags.writeable and np.array_equal(fast, obs) and seq is None and task is None
    slow, _, _ = P.decode_act(data)  # another size than the base's: through msgpack, same values
    assert np.array_equal(slow, obs)
    reply = P.ActReplyEncoder("pendulum-g6", "sha256:" + "0" * 64)(np.array([1.5], np.float32), 3)
    assert P.decode_act_reply(reply, 1).action.tolist() == [1.5]
    assert P.decode_act_reply(reply, None).seq == 3
    with pytest.raises(P.BadReply, match=r"action must be 4 float32 \(16 bytes of bin\)"):
        P.decode_act_reply(reply)  # Meta-World's size by default
    with pytest.raises(P.BadReply, match="action must be float32 bin"):
        P.decode_act_reply(msgpack.packb({"action": b"", "task": "t", "adapter": "sha256:" + "0" * 64}), None)


# --------------------------------------------------------------------------- any Gymnasium env


def test_env_spec_builds_registered_ids_and_classes():
    from policylib.train.gymenv import EnvSpec, SuccessRule, parse_env_kwargs

    assert parse_env_kwargs(["g=12", "name=abc", "flag=true"]) == {"g": 12, "name": "abc", "flag": True}
    with pytest.raises(ConfigError, match="--env-kwargs takes NAME=VALUE, got 'g'"):
        parse_env_kwargs(["g"])
    env = EnvSpec("gymnasium.envs.classic_control.pendulum:PendulumEnv", {"g": 12.0}).make(seed=1)
    assert env.unwrapped.g == 12.0
    env.close()
    with pytest.raises(ConfigError, match="the action space must be a flat Box"):
        EnvSpec("CartPole-v1").make()
    with pytest.raises(ConfigError, match="--env No-Such-Env-v0"):
        EnvSpec("No-Such-Env-v0").make()
    with pytest.raises(ConfigError, match=r"--env Pendulum-v1 \{'gravity': 3\}"):
        EnvSpec("Pendulum-v1", {"gravity": 3}).make()
    with pytest.raises(ConfigError, match="cannot import Nope from gymnasium"):
        EnvSpec("gymnasium:Nope").make()
    with pytest.raises(ConfigError, match="success return threshold must be a finite number"):
        SuccessRule(min_return=float("nan"))
    rule = SuccessRule()
    assert rule.step_success({"is_success": 1.0}) and not rule.step_success({"success": 0.0, "is_success": 1.0})


def test_shipped_pendulum_adapters_beat_the_base_where_they_reached_the_bar():
    """The listing's numbers are real: the adapter of a task that reached the bar does at its gravity."""
    from policylib.files.artifacts import load_adapter, load_base
    from policylib.train.evaluate import evaluate
    from policylib.train.gymenv import EnvSpec, SuccessRule

    rule = SuccessRule(min_return=LISTING["success"]["success_return"])
    base_file = _object(LISTING["base"]["digest"])
    base = load_base(base_file)
    assert base.meta["family"]["name"] == LISTING["family"]["name"] == "pendulum-gravity"
    for task, entry in LISTING["tasks"].items():
        if not entry["reached_bar"]:
            continue
        env = EnvSpec("Pendulum-v1", entry["env"]["kwargs"], rule)
        adapter = load_adapter(_object(entry["adapter"]), base)
        res = evaluate(_actor(base, adapter), task, episodes=10, seed=123, gym_env=env)
        assert res.episodes == 10 and res.mean_return > -400, (task, res.episode_returns)


def _object(digest: str) -> Path:
    h = digest.split(":")[1]
    return PENDULUM / "store" / "objects" / "sha256" / h[:2] / h[2:]


def _actor(base, adapter):
    from policylib.files.artifacts import build_policy
    from policylib.train.evaluate import make_actor

    return make_actor(build_policy(base, adapter), adapter.obs_norm)
