"""Sweep plans: a YAML file listing fine-tuning runs, validated before anything starts.

A plan names a base policy, defaults for every run, and the runs themselves, either
listed one by one (``runs:``) or as grids (``grid:``) that expand to every combination::

    base: sha256:83fe...            # a digest in the shipped library's store, or a file path
    max_parallel: 2                 # optional: at most this many trainings at once
    defaults:                       # every key optional; a run may override each
      max_timesteps: 2000000        # the paper's fine-tuning budget
      eval_every: 100000
      eval_episodes: 50             # episodes per evaluation
      threads: 1                    # torch threads of one training
      cpus: 1                       # CPUs a run requests from Ray
      retries: 3                    # restarts (from the last checkpoint) after a worker dies
      hyperparams: ppo-small.yml    # optional hyperparameter file
      preset: lora-hi-lr            # optional named recipe (policylib/train/presets.yml)
    grid:                           # one grid or a list of grids
      - {tasks: [drawer-open-v3], modes: [full, scratch, lora], r: [1, 8], seeds: [0-4]}
    runs:
      - {task: hammer-v3, mode: lora, r: 1, seed: 5, max_timesteps: 1000000}

``mode`` is ``lora`` (needs ``r``; a run accepts ``rank``, a grid ``ranks``), ``full`` or ``scratch``
(PPO from scratch, no base). In a grid, ``full`` and ``scratch`` ignore ``r``, and a seed
entry may be a range ``A-B`` (inclusive). Grids expand seed by seed, so a plan cut short
holds the same number of seeds for each configuration. Relative paths are relative to the
plan file. Each run trains into ``<runs>/<mode>[<r>][-<preset>]/<task>-s<seed>``
(``runs/lora8/drawer-open-v3-s0``, ``runs/lora8-lora-hi-lr/...``, ``runs/full/...``, ``runs/scratch/...``).

:func:`load_plan` reads and checks a plan; every error (unknown task, with the closest
names; ``r`` not a positive integer; ``lora`` without ``r``; a missing base or
hyperparameter file; an unknown preset, or a LoRA preset on another mode; two entries
naming the same run) is a
:class:`~policylib.errors.ConfigError` raised before any run starts.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError, field_validator

from policylib.errors import ConfigError
from policylib.library import LIBRARY_DIR
from policylib.lora.config import validate_r

Mode = Literal["lora", "full", "scratch"]
#: The paper's fine-tuning budget (steps per run).
DEFAULT_MAX_TIMESTEPS = 2_000_000
_DIGEST = re.compile(r"sha256:[0-9a-f]{64}")
_SEED_RANGE = re.compile(r"\s*(\d+)\s*-\s*(\d+)\s*")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class RunOptions(_Strict):
    """Settings of a run that ``defaults`` sets for all runs and a run may override."""

    max_timesteps: int | None = Field(None, gt=0)
    eval_every: int | None = Field(None, gt=0)
    eval_episodes: int | None = Field(None, gt=0)
    threads: int | None = Field(None, gt=0)
    cpus: float | None = Field(None, gt=0)
    retries: int | None = Field(None, ge=0)
    hyperparams: str | None = None
    preset: str | None = None


class RunEntry(RunOptions):
    """One explicit run of ``runs:``."""

    task: str
    mode: Mode
    r: int | None = Field(None, validation_alias=AliasChoices("r", "rank"))
    seed: int = Field(ge=0)


class GridEntry(RunOptions):
    """A grid of ``grid:``: every task x configuration x seed."""

    tasks: list[str] = Field(min_length=1)
    modes: list[Mode] = Field(min_length=1)
    r: list[int] = Field(default_factory=list, validation_alias=AliasChoices("r", "ranks"))
    seeds: list[int | str] = Field(min_length=1)

    @field_validator("seeds")
    @classmethod
    def _expand_seeds(cls, seeds: list[int | str]) -> list[int]:
        out: list[int] = []
        for s in seeds:
            if isinstance(s, int):
                out.append(s)
                continue
            m = _SEED_RANGE.fullmatch(s)
            if m is None or int(m.group(1)) > int(m.group(2)):
                raise ValueError(f"a seed is an integer or a range A-B with A <= B, got {s!r}")
            out.extend(range(int(m.group(1)), int(m.group(2)) + 1))
        if any(s < 0 for s in out):
            raise ValueError("seeds must be >= 0")
        return out


class PlanFile(_Strict):
    """The YAML document of a plan, as written."""

    base: str | None = None
    max_parallel: int | None = Field(None, gt=0)
    defaults: RunOptions = Field(default_factory=RunOptions)
    grid: list[GridEntry] = Field(default_factory=list)
    runs: list[RunEntry] = Field(default_factory=list)

    @field_validator("grid", mode="before")
    @classmethod
    def _one_or_many(cls, v: Any) -> Any:
        return [v] if isinstance(v, dict) else v


@dataclass(frozen=True)
class SweepRun:
    """One fine-tuning run of a plan, fully resolved (absolute paths, no defaults left).

    :param out: the run directory (``<runs>/<mode>[<r>]/<task>-s<seed>``).
    :param base: the base policy file (``None`` for ``scratch``).
    :param eval_episodes: episodes per evaluation (``None``: the training's default, 50).
    :param cpus: CPUs the run requests from Ray.
    :param retries: how many times Ray restarts the run after its worker or training dies.
    :param preset: the named recipe of the run (``None``: the paper's configuration).
    """

    task: str
    mode: str
    r: int | None
    seed: int
    out: Path
    base: Path | None
    max_timesteps: int = DEFAULT_MAX_TIMESTEPS
    eval_every: int | None = None
    eval_episodes: int | None = None
    hyperparams: Path | None = None
    threads: int = 1
    cpus: float = 1
    retries: int = 3
    preset: str | None = None

    @property
    def config(self) -> str:
        """The configuration: ``lora8``, ``full`` or ``scratch``, with ``-<preset>`` for a recipe."""
        return config_dir(self.mode, self.r, self.preset)

    @property
    def name(self) -> str:
        """The run's name, its directory below the runs directory: ``lora8/drawer-open-v3-s0``."""
        return f"{self.config}/{self.task}-s{self.seed}"

    def command(self, python: str, *, resume: bool) -> list[str]:
        """The ``policylib finetune`` command line that trains (or resumes) this run."""
        cmd = [python, "-m", "policylib", "finetune", "--task", self.task, "--mode", self.mode]
        if self.mode == "lora":
            cmd += ["--rank", str(self.r)]
        if self.base is not None:
            cmd += ["--base", str(self.base)]
        cmd += ["--seed", str(self.seed), "--out", str(self.out), "--threads", str(self.threads)]
        cmd += ["--max-timesteps", str(self.max_timesteps)]
        if self.eval_every is not None:
            cmd += ["--eval-every", str(self.eval_every)]
        if self.eval_episodes is not None:
            cmd += ["--eval-episodes", str(self.eval_episodes)]
        if self.hyperparams is not None:
            cmd += ["--hyperparams", str(self.hyperparams)]
        if self.preset is not None:
            cmd += ["--preset", self.preset]
        return cmd + (["--resume"] if resume else [])


@dataclass(frozen=True)
class Plan:
    """A checked plan: its runs in order, and the plan's ``max_parallel`` (or ``None``)."""

    path: Path
    runs: tuple[SweepRun, ...]
    max_parallel: int | None = None


def config_dir(mode: str, r: int | None, preset: str | None = None) -> str:
    """The directory of a configuration's runs: ``lora8``, ``full``, ``scratch``, ``lora8-lora-hi-lr``."""
    name = f"lora{r}" if mode == "lora" else mode
    return f"{name}-{preset}" if preset else name


def run_dir(runs_root: Path, mode: str, r: int | None, task: str, seed: int, preset: str | None = None) -> Path:
    """The directory of a run: ``<runs_root>/<mode>[<r>][-<preset>]/<task>-s<seed>``."""
    return Path(runs_root) / config_dir(mode, r, preset) / f"{task}-s{seed}"


def resolve_base(ref: str, plan_dir: Path) -> Path:
    """The base policy file a plan names: a ``sha256:`` digest in the shipped library's
    store, or a path (relative to the plan's directory).

    :raises ConfigError: the digest is malformed or not in the store, or the file is missing.
    """
    if ref.startswith("sha256:"):
        if not _DIGEST.fullmatch(ref):
            raise ConfigError(f"base {ref!r} is not a digest (sha256: and 64 lowercase hex digits)")
        hexd = ref.split(":", 1)[1]
        path = LIBRARY_DIR / "store" / "objects" / "sha256" / hexd[:2] / hexd[2:]
        if not path.is_file():
            raise ConfigError(f"base {ref} is not in the shipped library's store ({LIBRARY_DIR / 'store'})")
        return path
    path = _resolve_path(ref, plan_dir)
    if not path.is_file():
        raise ConfigError(f"base file {path} not found")
    return path


def _resolve_path(ref: str, plan_dir: Path) -> Path:
    p = Path(ref).expanduser()
    return (p if p.is_absolute() else plan_dir / p).resolve()


def check_task_name(task: str, known: list[str], where: str) -> None:
    """:raises ConfigError: ``task`` is not a Meta-World task (the message names the closest ones)."""
    if task in known:
        return
    close = difflib.get_close_matches(task, known, n=3, cutoff=0.75)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else "; see `policylib tasks`"
    raise ConfigError(f"{where}: unknown task {task!r}{hint}")


def _read(path: Path) -> PlanFile:
    from policylib.trust.keys import read_bounded

    if not path.exists():
        raise ConfigError(f"plan {path} not found")
    text = read_bounded(path, 1 << 20, "plan file").decode("utf-8", "replace")  # a FIFO or a device: refused
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"cannot read plan {path}: {e}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"plan {path} must be a mapping with `runs:` and/or `grid:`")
    try:
        return PlanFile.model_validate(doc)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
        raise ConfigError(f"plan {path}: {loc}: {first['msg']}{more}") from None


def _entries(doc: PlanFile) -> list[tuple[str, dict[str, Any]]]:
    """Every run as ``(where, fields)``: grids first (seed by seed), then ``runs:``."""
    out: list[tuple[str, dict[str, Any]]] = []
    for gi, g in enumerate(doc.grid):
        where = f"grid[{gi}]"
        if "lora" in g.modes and not g.r:
            raise ConfigError(f"{where}: mode lora needs r (a list of LoRA ranks)")
        opts = g.model_dump(exclude={"tasks", "modes", "r", "seeds"}, exclude_none=True)
        configs = [(m, r) for m in g.modes for r in (g.r if m == "lora" else [None])]
        for seed in g.seeds:
            for task in g.tasks:
                for mode, r in configs:
                    out.append((where, dict(opts, task=task, mode=mode, r=r, seed=seed)))
    for i, run in enumerate(doc.runs):
        out.append((f"runs[{i}]", run.model_dump(exclude_none=True)))
    return out


def load_plan(path: Path, runs_root: Path) -> Plan:
    """Read and check a plan; expand its grids; resolve every run.

    :param path: the plan's YAML file.
    :param runs_root: the runs directory (each run trains in a directory below it).
    :raises ConfigError: the plan is unreadable or invalid (see the module docstring).
    :return: the checked :class:`Plan`.
    """
    from policylib.train.envs import list_tasks

    path = Path(path)
    doc = _read(path)
    plan_dir = path.resolve().parent
    entries = _entries(doc)
    if not entries:
        raise ConfigError(f"plan {path} lists no runs (give `runs:` and/or `grid:`)")
    known = list_tasks()
    needs_base = any(f["mode"] != "scratch" for _, f in entries)
    if needs_base and doc.base is None:
        raise ConfigError(f"plan {path}: lora and full runs need a `base:` (a file or a sha256: digest)")
    base = resolve_base(doc.base, plan_dir) if doc.base is not None else None
    defaults = doc.defaults.model_dump(exclude_none=True)
    hp_files: dict[str, Path] = {}
    runs: list[SweepRun] = []
    seen: dict[Path, str] = {}
    root = Path(runs_root).resolve()
    for where, fields in entries:
        f = dict(defaults, **fields)
        check_task_name(f["task"], known, where)
        run = _resolve_run(f, where, root, base, plan_dir, hp_files)
        if run.out in seen:
            raise ConfigError(f"{where}: run {run.name} is listed twice (also in {seen[run.out]})")
        seen[run.out] = where
        runs.append(run)
    return Plan(path=path, runs=tuple(runs), max_parallel=doc.max_parallel)


def _resolve_run(
    f: dict[str, Any], where: str, root: Path, base: Path | None, plan_dir: Path, hp_files: dict[str, Path]
) -> SweepRun:
    mode, r = f["mode"], f.get("r")
    if mode == "lora":
        if r is None:
            raise ConfigError(f"{where}: {f['task']} mode lora needs r (the LoRA rank)")
        try:
            validate_r(r)
        except ConfigError as e:
            raise ConfigError(f"{where}: {f['task']}: {e}") from None
    elif r is not None:
        raise ConfigError(f"{where}: {f['task']}: r applies to mode lora only (mode is {mode})")
    hp = f.get("hyperparams")
    if hp is not None and hp not in hp_files:
        hp_files[hp] = _resolve_path(hp, plan_dir)
        if not hp_files[hp].is_file():
            raise ConfigError(f"{where}: hyperparameter file {hp_files[hp]} not found")
    preset = f.get("preset")
    _check_preset(preset, mode, where, f["task"])
    given = {k: f[k] for k in ("max_timesteps", "eval_every", "eval_episodes", "threads", "cpus", "retries") if k in f}
    return SweepRun(
        task=f["task"],
        mode=mode,
        r=r,
        seed=f["seed"],
        out=run_dir(root, mode, r, f["task"], f["seed"], preset),
        base=None if mode == "scratch" else base,
        hyperparams=None if hp is None else hp_files[hp],
        preset=preset,
        **given,
    )


def _check_preset(preset: str | None, mode: str, where: str, task: str) -> None:
    """:raises ConfigError: an unknown preset, a preset on ``scratch``, or a LoRA preset on ``full``."""
    if preset is None:
        return
    from policylib.train.presets import get_preset

    try:
        p = get_preset(preset)
    except ConfigError as e:
        raise ConfigError(f"{where}: {task}: {e}") from None
    if mode == "scratch" or (p.changes_lora and mode != "lora"):
        raise ConfigError(f"{where}: {task}: preset {preset} does not apply to mode {mode}")
