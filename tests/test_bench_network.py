"""``policylib bench network`` without the lab: windows of a run, the TLS sections, the lab's PKI.

The lab runs themselves are in tests/test_netfaults.py and tests/test_netfaults_tls.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.network import conditions, one_link, summarize, window
from benchmarks.network_pki import LAB_SUFFIX, lab_pki
from benchmarks.network_report import write_docs
from benchmarks.render import record_path, render_all
from policylib.errors import ConfigError

SHORT = {c.name: c for c in conditions(short=True)}


def _doc(executed=None) -> dict:
    """A driver's document: three periods (a good reply, a timeout, a good reply) and a SAFE_STOP."""
    return {
        "deadline_ms": 20.0,
        "ticks": [[1.0, "ok", 5.0, "running"], [2.0, "timeout", None, "running"], [3.0, "ok", 4.0, "running"]],
        "events": [[2.5, "safe_stop"]],
        "executed": executed
        if executed is not None
        else [[1, "policy", 5.0], [2, "fallback", 0.0], [3, "policy", 4.0]],
        "steps": [[1.001, True], [2.001, True], [3.001, True]],
        "episodes": [],
    }


def test_conditions_of_one_run_share_one_link():
    one_link([SHORT["clean"], SHORT["partition"]])
    with pytest.raises(ValueError, match=r"all go through the proxy, or none does; got direct \(direct: True\)"):
        one_link([SHORT["direct"], SHORT["clean"]])
    with pytest.raises(ValueError, match="got none"):
        one_link([])


def test_a_window_keeps_the_periods_events_and_actions_of_its_time():
    w = window(_doc(), 1.5, 3.5)
    assert [t[0] for t in w["ticks"]] == [2.0, 3.0] and w["events"] == [[2.5, "safe_stop"]]
    assert w["executed"] == [[2, "fallback", 0.0], [3, "policy", 4.0]] and len(w["steps"]) == 2
    r = summarize(SHORT["clean"], w, {})
    assert (r["acts"], r["ok"], r["holds"], r["policy_actions"], r["safe_stops"]) == (2, 1, 1, 1, 1)
    assert r["audit"]["one_policy_action_per_good_reply"] and r["audit"]["executed_matches_steps"]
    odd = window(_doc(executed=[[1, "policy", 5.0]]), 1.5, 3.5)  # counts disagree: no pairing, all kept
    assert odd["executed"] == [[1, "policy", 5.0]] and len(odd["steps"]) == 2
    assert not summarize(SHORT["clean"], odd, {})["audit"]["executed_matches_steps"]


def test_the_tls_matrix_has_sections_of_its_own(tmp_path: Path):
    md = tmp_path / "benchmarks.md"
    rows = [summarize(SHORT["clean"], _doc(), {})]
    write_docs(rows, md, hz=50.0, short=True)
    write_docs(rows, md, hz=50.0, short=True, tls=True)
    text, bounds = md.read_text(), (tmp_path / "controller.md").read_text()
    assert "`policylib bench network --short`:" in text and "plain TCP" in text
    assert "`policylib bench network --short --tls`:" in text and "mutual TLS" in text
    assert "<!-- bench:network-bounds:start -->" in bounds and "<!-- bench:network-bounds-tls:start -->" in bounds
    assert json.loads(record_path(md, "network-tls").read_text())["tls"] is True
    md.unlink()
    assert {"network", "network-tls"} <= set(render_all(md)) and md.read_text() == text


def test_the_lab_copies_of_the_secure_init_configs_differ_in_shared_memory_only(tmp_path: Path):
    configs = lab_pki(tmp_path / "pki", "10.9.0.1", ["r0"], 7447)
    assert {"router", "r0-server", "r0-controller", "supervisor", "operator"} <= set(configs)
    for name, path in configs.items():
        assert path.name == name + LAB_SUFFIX
        copy = json.loads("\n".join(path.read_text().splitlines()[1:]))
        orig = json.loads("\n".join((tmp_path / "pki" / f"{name}.json5").read_text().splitlines()[1:]))
        assert copy["transport"].pop("shared_memory") == {"enabled": False} and copy == orig
    assert "access_control" in json.loads("\n".join(configs["router"].read_text().splitlines()[1:]))
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        lab_pki(tmp_path / "pki", "10.9.0.1", ["r0"], 7447)
