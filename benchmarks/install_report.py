"""The report of ``policylib bench install``: the console table and the ``install`` section of docs/benchmarks.md.

The figures come from :func:`benchmarks.install.run_install_bench`: per install (``robot``,
``full``) what :func:`~benchmarks.install.describe` found and the start-up summary
(:func:`~benchmarks.install.summarize`).
"""

from __future__ import annotations

from typing import Any

from benchmarks.common import md_table, print_table

__all__ = ["DEFAULT_NOTE", "FULL", "ROBOT", "print_install_table", "render"]

#: The names of the two installs in the figures.
ROBOT, FULL = "robot", "full"
#: The section's remark on the machine unless the run gives its own.
DEFAULT_NOTE = "The machine is shared with other work, so the start-up times are noisy."


def _yes_no(value: bool | None) -> str:
    return "n/a" if value is None else ("yes" if value else "no")


def _mb(n_bytes: int) -> str:
    return f"{n_bytes / 1e6:,.0f}"


def _rss(env: dict[str, Any]) -> str:
    rss = env["startup"]["rss_mib"]
    return "n/a" if rss is None else f"{rss:.0f}"


def _rows(res: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The table's rows: one measure, then its robot and full figures."""
    r, f = res["envs"][ROBOT], res["envs"][FULL]
    return [
        ("installed size, site-packages (MB)", _mb(r["site_bytes"]), _mb(f["site_bytes"])),
        ("installed size, whole environment (MB)", _mb(r["venv_bytes"]), _mb(f["venv_bytes"])),
        ("files in site-packages", f"{r['site_files']:,}", f"{f['site_files']:,}"),
        ("torch importable", _yes_no(r["torch"] is not None), _yes_no(f["torch"] is not None)),
        ("torch mapped by `serve`", _yes_no(r["startup"]["torch_loaded"]), _yes_no(f["startup"]["torch_loaded"])),
        ("`serve` start to first status, p50 (s)", f"{r['startup']['p50_s']:.2f}", f"{f['startup']['p50_s']:.2f}"),
        ("`serve` start to first status, p99 (s)", f"{r['startup']['p99_s']:.2f}", f"{f['startup']['p99_s']:.2f}"),
        ("`serve` RSS at first status, p50 (MiB)", _rss(r), _rss(f)),
    ]


def _few(n: int) -> str:
    return " (with fewer than 100, the p99 is about the slowest start)" if n < 100 else ""


def _largest(env: dict[str, Any]) -> str:
    return ", ".join(f"`{name}` {size / 1e6:,.0f} MB" for name, size in env["largest"])


def render(res: dict[str, Any]) -> str:
    """The markdown of the ``install`` section."""
    r, f = res["envs"][ROBOT], res["envs"][FULL]
    n, ratio = r["startup"]["n"], f["site_bytes"] / max(r["site_bytes"], 1)
    lines = [
        "## Install (`policylib bench install`)",
        "",
        f"Run {res['date']} on {res['machine']}. {res['note']}",
        "",
        f"The robot install is `pip install policylib` without extras (built from the checkout's package "
        f"sources) in a fresh virtual environment, Python {r['python']}; the full install is the "
        f"environment the benchmark runs in (`scripts/setup.sh`: every extra), torch {f['torch'] or 'absent'}.",
        "",
        *md_table(("measure", "robot install", "full install"), _rows(res)),
        "",
        f"- The full site-packages is **{ratio:.0f}x** the robot one. Largest in the robot install: {_largest(r)}; "
        f"in the full install: {_largest(f)}.",
        f"- Start-up: wall time from the start of `python -m policylib serve --store STORE --listen "
        f"tcp/127.0.0.1:PORT --task {res['task']}` (a fresh copy of a store seeded with the shipped library) until "
        f"the server answers its first `status` query on loopback, probed every {res['poll_s'] * 1e3:.0f} ms with a "
        f"client-mode session. {n} timed starts per install{_few(n)}, alternating robot/full, after {res['warmup']} "
        "untimed start of each (warm page cache); the server selects the task before it opens its session, so "
        "the answer means ready to act.",
        f"- `pip install` of the robot install took {res['pip_install_s']:.0f} s (downloads included).",
    ]
    return "\n".join(lines)


def print_install_table(res: dict[str, Any]) -> None:
    """Print the comparison table on the console."""
    title = f"robot install vs full install ({res['envs'][ROBOT]['startup']['n']} starts each)"
    print_table(title, ("measure", "robot install", "full install"), _rows(res), caption=res["machine"])
