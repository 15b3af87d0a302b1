"""SB3 interop commands: ``policylib import-base`` and ``policylib export``.

SB3's loaders unpickle parts of their files: import only trusted files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from policylib.cli.common import run


def import_base_cmd(
    model_zip: Path = typer.Argument(..., help="A TRUSTED SB3 PPO zip (SB3's loader unpickles parts of it)."),
    out: Path = typer.Option(..., help="Base file to write (.safetensors)."),
    vecnormalize: Path | None = typer.Option(None, help="The run's TRUSTED VecNormalize pickle (obs statistics)."),
    task: str | None = typer.Option(None, help="Task the model was trained on (metadata)."),
    family: Path | None = typer.Option(
        None,
        help='Task family file, JSON {"name": ..., "tasks": [...]}: the task names the base serves '
        "(default: Meta-World v3 for a 39-observation, 4-action policy; otherwise any task name).",
    ),
) -> None:
    """Turn a trusted SB3 PPO zip into a policylib base (safetensors + JSON metadata).

    The base records the policy's observation and action spaces, its network, the
    ``--vecnormalize`` statistics and its task family.
    """
    from policylib.family import read_family
    from policylib.files.sb3 import import_sb3

    extra: dict[str, Any] = {"task": task} if task else {}
    if family is not None:
        extra["family"] = run(read_family, family).to_meta()
    digest = run(import_sb3, model_zip, out, vecnormalize, extra or None)
    typer.echo(digest)


def export_cmd(
    base: Path = typer.Option(..., help="Base (or full fine-tune) file."),
    adapter: Path | None = typer.Option(None, help="Adapter to merge into the base."),
    out: Path = typer.Option(..., help="SB3 zip to write; the VecNormalize pickle goes beside it."),
) -> None:
    """Write a merged plain SB3 PPO zip that `PPO.load` runs (+ <stem>.vecnormalize.pkl)."""
    from policylib.files.artifacts import load_adapter, load_base
    from policylib.files.sb3 import export_sb3
    from policylib.train.hyperparams import load_hyperparams

    b = run(load_base, base)
    a = run(load_adapter, adapter, b) if adapter else None
    hp = run(load_hyperparams, a.task if a is not None else b.meta.get("task", "default"))
    zip_path, vn_path = run(export_sb3, b, out, a, ppo_kwargs=hp.ppo_kwargs())
    typer.echo(f"{zip_path}\n{vn_path}")
