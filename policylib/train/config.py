"""What defines a training run (:class:`TrainConfig`) and what it has done so far (:class:`RunState`)."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from policylib.errors import ConfigError
from policylib.library.paths import portable_path
from policylib.lora.config import LoraConfig
from policylib.spec import EVAL_EPISODES, SUCCESS_THRESHOLD
from policylib.train.envs import check_task
from policylib.train.gymenv import EnvSpec


def _check_task_name(task: str) -> None:
    from adapters_store.names import validate_task_name

    try:
        validate_task_name(task)
    except ValueError as e:
        raise ConfigError(str(e)) from None


Mode = Literal["base", "lora", "full", "scratch"]
MODES: tuple[str, ...] = ("base", "lora", "full", "scratch")

#: How rollouts run the policy: ``numpy`` (:mod:`policylib.train.rollout`: a NumPy snapshot of
#: the actor per step, the critic once per rollout, :class:`~policylib.train.vecnorm.LeanVecNormalize`)
#: or ``sb3`` (SB3's own ``collect_rollouts`` and ``VecNormalize``). Both sample the same actions.
RolloutBackend = Literal["numpy", "sb3"]
ROLLOUT_BACKENDS: tuple[str, ...] = ("numpy", "sb3")


def check_backend(backend: str) -> RolloutBackend:
    """Return ``backend`` if it is one of :data:`ROLLOUT_BACKENDS`.

    :raises ConfigError: otherwise.
    """
    if backend not in ROLLOUT_BACKENDS:
        raise ConfigError(f"rollout backend must be one of {', '.join(ROLLOUT_BACKENDS)}, got {backend!r}")
    return backend  # type: ignore[return-value]


#: The output formats of SB3's logger (``stdout``: the rollout/train table on the terminal).
LOG_FORMATS: tuple[str, ...] = ("stdout", "csv", "tensorboard", "json", "log")


def _file_digest(path: Path | None) -> str | None:
    """``sha256:<hex>`` of a file, or ``None`` (no path, or unreadable)."""
    from adapters_store.names import digest_of

    try:
        return None if path is None else str(digest_of(Path(path).read_bytes()))
    except OSError:
        return None


@dataclass
class TrainConfig:
    """Everything that defines a run (stored in its record and checkpoint).

    :param task: Meta-World task name.
    :param mode: ``base`` (train a base policy), ``lora`` / ``full`` (fine-tune ``base_path``),
        ``scratch`` (PPO from scratch on a target task, the transfer baseline).
    :param out: the run directory (see :mod:`policylib.train.rundir`).
    :param timesteps: step budget (the fine-tune budget is the paper's 2M).
    :param base_path: the base file a fine-tune starts from.
    :param lora_config: the LoRA settings of a ``lora`` run (``None`` for every other mode).
    :param seed: seed of the training envs and PPO.
    :param eval_every: evaluate (and checkpoint) at the first rollout boundary at least this
        many steps after the previous evaluation.
    :param eval_episodes: episodes per evaluation.
    :param eval_seed: seed of the evaluation env; defaults to ``10_000 + seed``.
    :param eval_screen: end an evaluation early (after >= 10 episodes) once it can no longer
        reach ``success_threshold``; the early-stop decision is unchanged, and the final
        evaluation of a run always covers all ``eval_episodes``.
    :param success_threshold: the success rate that solves the task.
    :param early_stop: stop training once an evaluation reaches ``success_threshold``.
    :param hyperparams_file: a hyperparameter YAML (default: the paper's, ``ppo.yml``).
    :param threads: torch threads.
    :param rollout: how rollouts run the policy (:data:`ROLLOUT_BACKENDS`).
    :param tensorboard_log: a TensorBoard log directory, or ``None``.
    :param progress_bar: show SB3's progress bar.
    :param env: a Gymnasium environment to train and evaluate on (``finetune --env``); ``task`` is
        then any valid task name, the adapter's name in the store. ``None``: Meta-World's ``task``.
    :param log_formats: SB3 logger formats (of :data:`LOG_FORMATS`) written into the run
        directory's ``logs/`` (``stdout``: the table on the terminal); empty: SB3's own logger
        (TensorBoard only with ``tensorboard_log``).
    :param preset: a named recipe of :mod:`policylib.train.presets` (``None``: the paper's
        configuration). Its LoRA settings and evaluation interval are already in
        ``lora_config`` and ``eval_every`` (:func:`with_preset`); the session applies the rest.
    """

    task: str
    mode: Mode
    out: Path
    timesteps: int
    base_path: Path | None = None
    lora_config: LoraConfig | None = None
    seed: int = 0
    eval_every: int = 100_000
    eval_episodes: int = EVAL_EPISODES
    eval_seed: int | None = None
    eval_screen: bool = True
    success_threshold: float = SUCCESS_THRESHOLD
    early_stop: bool = True
    hyperparams_file: Path | None = None
    threads: int = 1
    rollout: RolloutBackend = "numpy"
    tensorboard_log: Path | None = None
    progress_bar: bool = False
    log_formats: tuple[str, ...] = ()
    preset: str | None = None
    env: EnvSpec | None = None

    def validate(self) -> TrainConfig:
        """Check the configuration before anything is built.

        :raises UnknownTaskError: if Meta-World does not know the task (without ``env``).
        :raises ConfigError: on any other invalid value.
        :return: ``self``.
        """
        if self.env is None:
            check_task(self.task)
        else:
            _check_task_name(self.task)
        if self.mode not in MODES:
            raise ConfigError(f"mode must be base, lora, full or scratch, got {self.mode!r}")
        if self.timesteps <= 0:
            raise ConfigError(f"timesteps must be > 0, got {self.timesteps}")
        if self.eval_every <= 0 or self.eval_episodes <= 0:
            raise ConfigError("eval_every and eval_episodes must be > 0")
        if not 0.0 < self.success_threshold <= 1.0:
            raise ConfigError(f"success threshold must be in (0, 1], got {self.success_threshold}")
        if self.mode in ("lora", "full") and self.base_path is None:
            raise ConfigError(f"mode {self.mode} needs a base policy (--base)")
        if self.mode == "lora" and not isinstance(self.lora_config, LoraConfig):
            raise ConfigError("mode lora needs a LoRA config (--rank)")
        if self.mode != "lora" and self.lora_config is not None:
            raise ConfigError(f"--rank applies to --mode lora only (mode is {self.mode})")
        if self.threads <= 0:
            raise ConfigError("threads must be > 0")
        check_backend(self.rollout)
        if self.preset is not None:
            from policylib.train.presets import get_preset

            if self.mode in ("base", "scratch"):
                raise ConfigError(f"--preset applies to fine-tunes (lora, full); mode is {self.mode}")
            if get_preset(self.preset).changes_lora and self.mode != "lora":
                raise ConfigError(f"preset {self.preset} changes the LoRA settings: it needs --mode lora")
        bad = [f for f in self.log_formats if f not in LOG_FORMATS]
        if bad:
            raise ConfigError(f"unknown log format(s) {', '.join(bad)}; expected some of {', '.join(LOG_FORMATS)}")
        tensorboard = "tensorboard" in self.log_formats or self.tensorboard_log is not None
        if tensorboard and importlib.util.find_spec("tensorboard") is None:
            flag = "--log-format tensorboard" if "tensorboard" in self.log_formats else "--tensorboard"
            raise ConfigError(f"{flag} needs the tensorboard package: pip install 'policylib[tensorboard]'")
        return self

    @property
    def resolved_eval_seed(self) -> int:
        """The evaluation env's seed: :attr:`eval_seed`, or ``10_000 + seed``."""
        return self.eval_seed if self.eval_seed is not None else 10_000 + self.seed

    def to_json(self) -> dict[str, Any]:
        """The configuration as JSON (the LoRA settings as ``lora_config``).

        Paths are portable (:func:`policylib.library.paths.portable_path`): relative to the
        repository that holds them, so a committed record names no directory of the machine
        that wrote it; a base file outside any repository is named by its digest.
        """
        d = dict(self.__dict__)
        for k in ("out", "hyperparams_file", "tensorboard_log"):
            d[k] = portable_path(d[k])
        d["base_path"] = portable_path(self.base_path, fallback="") or _file_digest(self.base_path)
        d["lora_config"] = None if self.lora_config is None else self.lora_config.to_meta()
        d["log_formats"] = list(self.log_formats)
        d["env"] = None if self.env is None else self.env.to_json()
        return d


def with_preset(cfg: TrainConfig, eval_every_given: bool = False) -> TrainConfig:
    """``cfg`` with its preset's LoRA settings and evaluation interval (unchanged without a preset).

    :param cfg: the run, with ``preset`` set.
    :param eval_every_given: the command line set ``eval_every`` (it wins over the preset's).
    :raises ConfigError: an unknown preset, or a LoRA preset for a run without LoRA settings.
    :return: a new configuration.
    """
    import dataclasses

    from policylib.train.presets import get_preset

    if cfg.preset is None:
        return cfg
    p = get_preset(cfg.preset)
    changes: dict[str, Any] = {}
    if p.changes_lora:
        if cfg.lora_config is None:
            raise ConfigError(f"preset {cfg.preset} changes the LoRA settings: it needs --mode lora and --rank")
        changes["lora_config"] = p.apply_lora(cfg.lora_config)
    if p.eval_every is not None and not eval_every_given:
        changes["eval_every"] = p.eval_every
    return dataclasses.replace(cfg, **changes)


@dataclass
class RunState:
    """Mutable bookkeeping of a run; persisted in checkpoints and the run record."""

    curve: list[dict[str, Any]] = field(default_factory=list)
    last_eval_at: int | None = None
    timesteps_to_success: int | None = None
    train_seconds: float = 0.0  # env + update time, evaluations excluded
    eval_seconds: float = 0.0
    wall_seconds: float = 0.0
    sessions: int = 0

    def to_json(self) -> dict[str, Any]:
        """The state as JSON."""
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunState:
        """Inverse of :meth:`to_json` (unknown keys are ignored)."""
        keys = cls.__dataclass_fields__.keys()
        return cls(**{k: v for k, v in d.items() if k in keys})
