import json
from pathlib import Path

import pytest

from policylib.report import tables as report

REPO = Path(__file__).resolve().parents[1]


def test_params_table_matches_paper_exactly():
    rows = report.params_table()
    assert [r["trainable"] for r in rows] == [4082, 8160, 16316, 32628, 48940, 675609]
    assert all(r["match"] for r in rows)
    md = report.render_params(rows)
    assert "| lora-8 | 32,628 | 32,628 | True | 95.2 |" in md


def test_storage_from_real_files():
    sizes = report.artifact_sizes()
    # base = 675,609 float32 + 78 normalization floats + header
    assert 675_687 * 4 < sizes["base"] < 675_687 * 4 + 8192
    assert 32_628 * 4 < sizes["adapter_r8"] < 32_628 * 4 + 8192
    assert sizes["adapter_r8_actor"] < sizes["adapter_r8"] / 1.8
    rows = report.storage_table(sizes)
    by_n = {r["n"]: r for r in rows}
    assert by_n[10]["savings_pct"] > 85 and by_n[50]["savings_pct"] > 90
    assert by_n[50]["full_mb"] == round(50 * sizes["full"] / 1e6, 2)


def test_reproduction_report_from_real_run_records(tiny_base, tiny_adapter, tmp_path):
    import shutil

    from policylib.report.reproduction import build

    runs = tmp_path / "runs"
    shutil.copytree(tiny_base, runs / "base", ignore=shutil.ignore_patterns("checkpoints"))
    shutil.copytree(tiny_adapter, runs / "lora", ignore=shutil.ignore_patterns("checkpoints"))
    preset = runs / "lora-preset"  # the same run, recorded as a preset's: its own configuration
    shutil.copytree(tiny_adapter, preset, ignore=shutil.ignore_patterns("checkpoints"))
    record = json.loads((preset / "run.json").read_text())
    (preset / "run.json").write_text(json.dumps({**record, "preset": "lora-hi-lr"}))
    md = build(runs, tmp_path / "docs").read_text()
    assert "| drawer-open-v3 | lora-4+lora-hi-lr | 1 |" in md
    assert "## Base policy" in md and "`pick-place-v3` seed 3" in md
    assert "| drawer-open-v3 | lora-4 | 1 |" in md and "[" in md.split("| drawer-open-v3 | lora-4 | 1 |")[1][:30]
    assert "## Shipped library: held-out evaluation" in md and "| base | pick-place-v3 |" in md
    assert (tmp_path / "docs" / "figures" / "timesteps_to_success.png").stat().st_size > 1000
    assert (tmp_path / "docs" / "figures" / "success_curves.png").stat().st_size > 1000


def _s(runs, solved, tts=()):
    return {"runs": runs, "solved": solved, "failed": runs - solved, "in_progress": 0, "tts": list(tts), "final": []}


def _verdicts(summary):
    from policylib.report.findings import paper_findings

    return [f.verdict for f in paper_findings(summary)]


def test_paper_findings_verdicts_follow_the_intervals():
    from policylib.report.findings import EASY_TASKS, paper_findings

    assert _verdicts({}) == ["not run"] * 5
    decided = {(t, "lora-1"): _s(40, 40) for t in EASY_TASKS}  # 40/40: lower bound 91% >= 90%
    decided |= {(t, "lora-4"): _s(10, 10) for t in ("basketball-v3", "peg-unplug-side-v3")}
    decided[("peg-unplug-side-v3", "lora-1")] = _s(10, 0)
    decided[("basketball-v3", "lora-1")] = _s(20, 2)  # failed 18/20: [70%, 97%], inside (50%, 100%)
    decided[("drawer-open-v3", "lora-8")] = _s(10, 10)
    decided[("drawer-open-v3", "full")] = _s(10, 0)
    decided[("drawer-open-v3", "scratch")] = _s(10, 0)
    assert _verdicts(decided) == ["agrees"] * 5
    rows = paper_findings(decided)
    assert "hammer-v3: lora-1 40/40 [91%, 100%]" in rows[0].ours and "lower bound" in rows[0].decided_by
    assert "failed 18/20 [70%, 97%]" in rows[2].ours
    assert "basketball-v3: lora-4 10/10" in rows[1].ours  # only the ranks that were run are named
    two = decided | {("basketball-v3", "lora-8"): _s(5, 1)}
    assert "basketball-v3: lora-4/8 11/15" in paper_findings(two)[1].ours
    assert "peg-unplug-side-v3: lora-2/4/8 not run" in paper_findings({})[1].ours
    assert "LoRA (all ranks) 50/50" in rows[3].ours  # 40 + 10 runs of drawer-open LoRA, pooled

    reversed_ = dict(decided)
    reversed_[("hammer-v3", "lora-1")] = _s(5, 0)  # upper bound 43% < 90%
    reversed_[("basketball-v3", "lora-4")] = _s(10, 0)
    reversed_[("basketball-v3", "lora-1")] = _s(20, 18)  # failed 2/20: upper bound 30% <= 50%
    reversed_[("drawer-open-v3", "lora-1")] = _s(40, 0)
    reversed_[("drawer-open-v3", "lora-8")] = _s(10, 0)
    reversed_[("drawer-open-v3", "scratch")] = _s(10, 10)
    reversed_[("drawer-open-v3", "full")] = _s(2, 0)  # LoRA 0/50 against full 0/2: the intervals overlap
    assert _verdicts(reversed_) == ["disagrees", "disagrees", "disagrees", "undecided", "disagrees"]

    few = {k: _s(3, 2) for k in decided}  # 2/3 everywhere: every interval overlaps its claim
    assert _verdicts(few) == ["undecided"] * 5


def test_findings_table_states_how_each_verdict_is_decided():
    from policylib.report.findings import paper_findings, render_findings

    summary = {("window-open-v3", "lora-1"): _s(3, 3, [1e5, 2e5, 3e5])}
    md = "\n".join(render_findings(paper_findings(summary), summary))
    assert "| paper | ours: solved/runs [95% interval] | decided by | since the last report | verdict |" in md
    assert "window-open-v3: lora-1 3/3 [44%, 100%]" in md and "**undecided**" in md and "**not run**" in md
    assert "3 to 3 finished runs" in md


def test_paper_flop_convention_from_the_shapes():
    from policylib.report.flops import PAPER_FLOPS, forward_macs, lora_macs_per_r, paper_convention_flops

    assert forward_macs() == 673_200 and lora_macs_per_r() == 4_078
    assert {c: paper_convention_flops(c) for c in PAPER_FLOPS} == PAPER_FLOPS
    assert paper_convention_flops("full") == 26 * 673_200 + 260
    assert paper_convention_flops("lora-8") == 18 * 673_200 + 26 * 4_078 * 8 + 260
    with pytest.raises(ValueError, match="no FLOP convention for configuration 'scratch'"):
        paper_convention_flops("scratch")


def test_table_iv_shows_both_conventions():
    import json

    from policylib.report.flops import flops_discussion

    rows = json.loads((REPO / "docs" / "report" / "flops.json").read_text())  # measured by `policylib report flops`
    md = report.render_flops(rows)
    assert "| configuration | FlopCounterMode FLOP/step | FlopCounterMode MAC/step | paper convention |" in md
    assert "| full | 39,768,000 | 19,884,000 | 17,503,460 | 17,503,460 | True |" in md
    text = flops_discussion(rows)
    assert "F = 673,200" in text and "L = 4,078" in text and "Inferred" in text


def test_mean_curve_carries_each_run_forward():
    import numpy as np

    from policylib.report.records import mean_curve

    a = {"eval_curve": [{"timesteps": 100, "success_rate": 0.2}, {"timesteps": 200, "success_rate": 1.0}]}
    b = {"eval_curve": [{"timesteps": 150, "success_rate": 0.4}, {"timesteps": 300, "success_rate": 0.6}]}
    xs, ys = mean_curve([a, b])
    assert xs.tolist() == [100, 150, 200, 300]
    assert np.allclose(ys, [0.1, 0.3, 0.7, 0.8])  # b is 0 before its first eval; a stays at 1.0 after it stopped


def test_records_name_the_rank_either_way():
    from policylib.library.selection import config_name
    from policylib.lora.config import record_r
    from policylib.report.records import wilson95
    from policylib.stats import wilson_interval

    flat = {"mode": "lora", "rank": 4, "config": {"rank": 4}}
    nested = {"mode": "lora", "lora_config": {"r": 8, "lora_alpha": 8.0, "target_modules": []}}
    in_config = {"mode": "lora", "config": {"lora_config": {"r": 2}}}
    assert [config_name(r) for r in (flat, nested, in_config)] == ["lora-4", "lora-8", "lora-2"]
    assert record_r({"mode": "full", "config": {"rank": None}}) is None
    assert config_name({"mode": "scratch"}) == "scratch"
    assert wilson95({"successes": 49, "episodes": 50}) == wilson_interval(49, 50)
    assert wilson95({"wilson95": [0.1, 0.9]}) == (0.1, 0.9)


def test_report_states_where_a_budget_ends():
    from policylib.report.reproduction import _comparisons

    def rec(budget: int) -> dict:
        return {"mode": "lora", "rollout_size": 8192, "config": {"eval_every": 100_000, "timesteps": budget}}

    lines = _comparisons([rec(2_000_000), rec(2_000_000)])
    assert "at rollout boundaries (8,192 steps)" in lines[0]
    assert "a budget of 2,000,000 steps trains to 2,007,040" in lines[1]  # 245 rollouts of 8,192
    assert len(_comparisons([rec(8192 * 3)])) == 1  # a budget on a boundary ends there: nothing to state
