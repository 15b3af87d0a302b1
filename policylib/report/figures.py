"""The figures of the reproduction report (matplotlib, Agg backend), written as PNG files."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from policylib.report.records import BUDGET, PAPER_TASKS, Summary, config_name, mean_curve
from policylib.spec import EVAL_EPISODES, SUCCESS_THRESHOLD


def _config_order(config: str) -> tuple[int, int, str]:
    """The paper's order: LoRA by rank (a preset after its rank's paper run), then the full
    fine-tune, then PPO from scratch."""
    name, _, preset = config.partition("+")
    if name.startswith("lora-"):
        return (0, int(name.split("-")[1]), preset)
    return (1 if name == "full" else 2, 0, preset)


def timesteps_boxplot(summary: Summary, path: Path) -> None:
    """Timesteps to success per configuration, one panel per task (the paper's Fig. 4), as boxplots.

    Each box is over the runs of a configuration that reached the bar; every such run is
    also drawn as a point. Below each configuration: solved/runs (failed runs ran the whole
    budget and have no timesteps to success).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in PAPER_TASKS if any(k[0] == t for k in summary)]
    if not tasks:
        return
    ncols = min(3, len(tasks))
    nrows = -(-len(tasks) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.4 * nrows), squeeze=False)
    for ax in axes.flat[len(tasks) :]:
        ax.set_visible(False)
    for ax, t in zip(axes.flat, tasks, strict=False):
        cfgs = sorted((c for task, c in summary if task == t), key=_config_order)
        data = [np.asarray(summary[(t, c)]["tts"], float) / 1e6 for c in cfgs]
        pos = np.arange(1, len(cfgs) + 1)
        ax.boxplot(data, positions=pos, widths=0.6, showfliers=False)
        for x, d in zip(pos, data, strict=False):
            ax.plot(np.full(len(d), x), d, "o", ms=3, color="C0", alpha=0.6)
        ax.set_xticks(pos, [f"{c}\n{summary[(t, c)]['solved']}/{summary[(t, c)]['runs']}" for c in cfgs])
        ax.set_ylim(0, BUDGET / 1e6)
        ax.set_title(t, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel(f"timesteps to >= {SUCCESS_THRESHOLD:.0%} success (M)", fontsize=8)
    fig.suptitle("Timesteps to success per configuration (below each: solved/runs)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def success_curves(records: list[dict[str, Any]], path: Path) -> None:
    """Evaluation success over timesteps, every run and the mean over finished runs, per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in PAPER_TASKS if any(r["task"] == t and r["mode"] != "base" for r in records)]
    if not tasks:
        return
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3), squeeze=False)
    for ax, t in zip(axes[0], tasks, strict=False):
        by_cfg = defaultdict(list)
        for r in records:
            if r["task"] == t and r["mode"] != "base":
                by_cfg[config_name(r)].append(r)
        for k, (c, rs) in enumerate(sorted(by_cfg.items())):
            for i, r in enumerate(rs):
                xs = [p["timesteps"] / 1e6 for p in r["eval_curve"]]
                ys = [p["success_rate"] for p in r["eval_curve"]]
                ls = ":" if r["status"] == "interrupted" else "-"  # dotted: in progress
                ax.plot(
                    xs,
                    ys,
                    ls,
                    color=f"C{k}",
                    lw=0.8 if len(rs) > 1 else 1.2,
                    label=f"{c} (n={len(rs)})" if i == 0 else None,
                    alpha=0.5 if len(rs) > 1 else 0.8,
                )
            done = [r for r in rs if r["status"] != "interrupted"]
            if len(done) > 1:  # the paper plots the mean over runs (this figure: over finished runs)
                mx, my = mean_curve(done)
                ax.plot(mx / 1e6, my, "-", color=f"C{k}", lw=2.2)
        ax.axhline(SUCCESS_THRESHOLD, color="grey", lw=0.5, ls="--")
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("timesteps (M)")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=6)
    axes[0, 0].set_ylabel(f"eval success (up to {EVAL_EPISODES} episodes)\nthick: mean over finished runs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def storage_plot(storage_rows: list[dict[str, Any]], path: Path) -> None:
    """Library storage against the number of policies (the paper's Table III as a plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["n"] for r in storage_rows]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(ns, [r["full_mb"] for r in storage_rows], "o-", label="full fine-tunes")
    ax.plot(ns, [r["base_lora_mb"] for r in storage_rows], "o-", label="base + LoRA r8")
    ax.plot(ns, [r["base_lora_actor_mb"] for r in storage_rows], "o-", label="base + actor-only r8")
    ax.set_xlabel("policies in the library")
    ax.set_ylabel("storage (MB)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
