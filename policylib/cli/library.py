"""``policylib library``: the shipped policy library (``policylib/library/data``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from adapters_store import Store
from policylib.cli.outputs import DOCS_OPTION, docs_output, out_option
from policylib.cli.store import STORE_OPTION
from policylib.cliopts import JSON_OPTION, setup_logging
from policylib.exitcodes import fail, run, user_errors
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.marks import BELOW_BAR, HELDOUT_KEYS, mark_of
from policylib.report.heldout import HELDOUT_EPISODES, HELDOUT_SECOND_SEED, HELDOUT_SEED, evaluate_library
from policylib.spec import SUCCESS_THRESHOLD

#: ``--library`` of every command.
_LIBRARY: Any = typer.Option(
    LIBRARY_DIR, help="Library directory (default: the package's policylib/library/data).", show_default=False
)

library_app = typer.Typer(no_args_is_help=True, help="The shipped policy library (policylib/library/).")


@library_app.command("build")
def library_build(
    base_run: Path = typer.Option(..., help="Run directory of the base (holds base.safetensors, run.json)."),
    runs: list[Path] = typer.Argument(..., help="LoRA run directories (the best run per task is shipped)."),
    out: Path = _LIBRARY,
    records: Path | None = typer.Option(
        None, help="Directory of run records the selection is recounted from, e.g. runs (default: the given runs)."
    ),
) -> None:
    """Build the shipped library: store with base + actor-only adapters, and library.json."""
    from policylib.library.build import build_library

    if records is not None and not records.is_dir():
        fail(f"--records {records}: no such directory")
    listing = run(build_library, base_run, runs, out, records)
    typer.echo(json.dumps(listing, indent=1))


@library_app.command("recount")
def library_recount(
    records: Path = typer.Option(Path("runs"), help="Directory of run records (runs/**/run.json)."),
    library: Path = _LIBRARY,
) -> None:
    """Restate each task's selection (runs considered, runs that reached the bar, rule) and mark from the records."""
    from policylib.library.selection import recount_listing

    if not records.is_dir():
        fail(f"--records {records}: no such directory")
    setup_logging()
    listing = run(recount_listing, library, records)
    for task, e in listing["tasks"].items():
        typer.echo(f"{task:32s} {(e.get('selection') or {}).get('statement', 'no run record')}")


@library_app.command("seed")
def library_seed(
    store: Path | None = STORE_OPTION,
    library: Path = _LIBRARY,
) -> None:
    """Copy the library's base and adapters into a store that holds no base (what `serve` does on a fresh robot)."""
    from policylib.library.seed import seed_store

    with user_errors():
        st = Store(store)
        n = seed_store(st, library)
    if n == 0:
        typer.echo(f"{st.root} already holds a base: nothing copied")
        return
    typer.echo(f"copied the library's base and {n} adapters into {st.root}")


@library_app.command("sign")
def library_sign(
    key: Path = typer.Option(..., "--key", help="Your private key file (NAME.key, from `policylib keys generate`)."),
    signer: str | None = typer.Option(None, "--signer", help="The signer's name (default: the key file's stem)."),
    store: Path | None = STORE_OPTION,
    library: Path = _LIBRARY,
    trust: list[Path] | None = typer.Option(
        None, "--trust", help="The server's trusted keys (as serve --trust): refuse a --key that is not one of them."
    ),
) -> None:
    """Sign the library's adapters with your key in a store (seeded first if it holds no base): `serve --trust` then accepts them."""
    from policylib.library.signing import check_trusted, sign_library

    with user_errors():
        if trust:
            check_trusted(key, trust)
        st = Store(store)
        added = sign_library(library, key, signer, store=st)
        total = len(read_listing(library)["tasks"])
    name = signer if signer is not None else key.stem
    for task in added:
        typer.echo(f"signed {task} as {name}")
    typer.echo(
        f"{len(added)} of {total} tasks signed as {name} in {st.root} ({total - len(added)} already were); "
        f"`policylib serve --trust {key.with_suffix('.pub')}` accepts them"
    )


@library_app.command("frames")
def library_frames_cmd(
    out: Path | None = out_option("img", "Directory to write <task>.png into"),
    docs: bool = DOCS_OPTION,
    task: list[str] | None = typer.Option(None, "--task", help="Only this task of the library (repeatable)."),
    size: int = typer.Option(240, help="Width and height of each frame in pixels."),
    seed: int = typer.Option(1000, help="Evaluation seed of the episode."),
    library: Path = _LIBRARY,
) -> None:
    """One PNG per task: the last frame of an evaluation episode, with the task, the step and the success drawn on.

    Rendered offscreen by MuJoCo (MUJOCO_GL, default egl; osmesa: apt-get install libosmesa6).
    """
    from policylib.report.frames import library_frames

    out = docs_output(out, docs, "img")
    out.mkdir(parents=True, exist_ok=True)
    done = run(library_frames, out, library, task or None, size, seed)
    for t, d in done.items():
        typer.echo(f"{d['path']}  {t}: {'success' if d['success'] else 'no success'} at step {d['steps']}")


@library_app.command("list")
def library_list(
    json_out: bool = JSON_OPTION,
    library: Path = _LIBRARY,
) -> None:
    """Policies of the library: held-out success and its mark against the bar, early-stopping success, selection."""

    listing = run(read_listing, library)
    if json_out:
        typer.echo(json.dumps(listing, indent=1))
        return
    bar = float(listing.get("success_bar", SUCCESS_THRESHOLD))
    b = listing["base"]
    bm = mark_of(b, bar).verdict
    typer.echo(
        f"base {b['digest']} ({b['task']}, eval success {_pct(b.get('eval_success'))}, {_heldout(b)}, "
        f"{_MARKS.get(bm, bm).format(bar=bar)})"
    )
    below = []
    for task, e in listing["tasks"].items():
        m = mark_of(e, bar)
        if m.verdict == BELOW_BAR:
            below.append((task, m))
        typer.echo(
            f"{task:32s} r{e['r']:<2d} success {_pct(e.get('eval_success'))}  {_heldout(e)}  "
            f"{_MARKS.get(m.verdict, m.verdict).format(bar=bar)}  {e['adapter']}"
        )
        sel = e.get("selection") or {}
        if sel.get("statement"):
            typer.echo(f"{'':32s} chosen: {sel['statement']}")
    for task, m in below:
        typer.echo(f"warning: {task} is {m.text()}; selecting it still works", err=True)
    typer.echo(
        "success: the early-stopping evaluation of training; held-out: `policylib library evaluate` (the mark "
        "against the bar comes from its 95% interval)."
    )


#: How ``list`` prints each mark.
_MARKS = {
    "at bar": "ok",
    "below bar": "BELOW {bar:.0%} BAR",
    "undecided": "undecided at {bar:.0%}",
    "not measured": "not measured",
}


@library_app.command("evaluate")
def library_evaluate(
    episodes: int = typer.Option(HELDOUT_EPISODES, help="Episodes per policy (50 per seed: 200 = 4 seeds x 50 goals)."),
    task: list[str] | None = typer.Option(
        None, "--task", help="Evaluate only this policy (a library task, or the base's task; repeatable)."
    ),
    library: Path = _LIBRARY,
    second: bool = typer.Option(
        False,
        "--second",
        help=f"Evaluate on the second, independent seed range (from {HELDOUT_SECOND_SEED:,}; recorded as "
        "heldout_second; the mark pools both ranges).",
    ),
    first_seed: int | None = typer.Option(
        None, help=f"First seed of the range (default {HELDOUT_SEED:,}, or {HELDOUT_SECOND_SEED:,} with --second)."
    ),
    json_out: bool = JSON_OPTION,
) -> None:
    """Held-out evaluation of every policy of the library on seeds no training used; writes library.json."""

    setup_logging()
    results = run(evaluate_library, library, episodes, task or None, first_seed, second)
    if json_out:
        typer.echo(json.dumps(results, indent=1))
        return
    for key, rec in results.items():
        typer.echo(f"{key:32s} {_heldout({'heldout': rec})}  seeds {rec['seeds']}")


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.0%}"


def _heldout(entry: dict) -> str:
    """``held-out 96.5% [93.0, 98.3] (193/200)`` per held-out set, or ``held-out -`` when not measured."""

    parts = []
    for key in HELDOUT_KEYS:
        h = entry.get(key)
        if h:
            lo, hi = h["wilson95"]
            parts.append(
                f"{100 * h['success']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] ({h['successes']}/{h['episodes']})"
            )
    return "held-out " + (" + ".join(parts) if parts else "-")
