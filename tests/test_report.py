from policylib import report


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

    from policylib.reproduction import build

    runs = tmp_path / "runs"
    shutil.copytree(tiny_base, runs / "base", ignore=shutil.ignore_patterns("checkpoints"))
    shutil.copytree(tiny_adapter, runs / "lora", ignore=shutil.ignore_patterns("checkpoints"))
    md = build(runs, tmp_path / "docs").read_text()
    assert "## Base policy" in md and "`pick-place-v3` seed 3" in md
    assert "| drawer-open-v3 | lora-4 | 1 |" in md
    assert (tmp_path / "docs" / "figures" / "timesteps_to_success.png").stat().st_size > 1000
    assert (tmp_path / "docs" / "figures" / "success_curves.png").stat().st_size > 1000
