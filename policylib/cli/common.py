"""What every command of ``policylib`` shares: exit codes, the error line, logging, the common
options, the check of task names and the reading of input files (the checks of an adapter
are :mod:`policylib.files.checks`).

The exit codes, :func:`fail` and :func:`user_errors` are those of :mod:`policylib.exitcodes`,
the options and :func:`setup_logging` those of :mod:`policylib.cliopts` (re-exported here);
``policylib-supervisor`` uses the same two modules. Every error prints exactly one line,
``error: <message>``, on stderr.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from policylib.cliopts import (
    CONNECT_OPTION,
    DEFAULT_ROBOT,
    JSON_OPTION,
    ROBOT_HELP,
    ROBOT_OPTION,
    VERBOSE_OPTION,
    ZENOH_CONFIG_OPTION,
    ZENOH_MODE_OPTION,
    ZENOH_MODES,
    check_zenoh_options,
    setup_logging,
    zenoh_mode_option,
)
from policylib.errors import AdapterError, UnknownTaskError
from policylib.exitcodes import (
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_UNREACHABLE,
    EXIT_USAGE,
    error_message,
    exit_code,
    fail,
    run,
    run_app,
    user_errors,
)
from policylib.family import METAWORLD_V3, TaskFamily

if TYPE_CHECKING:
    from adapters_store.formats import ParsedObject

__all__ = [
    "EXIT_OK",
    "EXIT_FAILURE",
    "EXIT_USAGE",
    "EXIT_UNREACHABLE",
    "DEFAULT_ROBOT",
    "ZENOH_MODES",
    "ROBOT_HELP",
    "ROBOT_OPTION",
    "CONNECT_OPTION",
    "ZENOH_MODE_OPTION",
    "ZENOH_CONFIG_OPTION",
    "VERBOSE_OPTION",
    "JSON_OPTION",
    "FORCE_OPTION",
    "fail",
    "exit_code",
    "error_message",
    "user_errors",
    "run",
    "run_app",
    "setup_logging",
    "zenoh_mode_option",
    "check_zenoh_options",
    "client_config",
    "emit_json",
    "progress",
    "warn",
    "check_task",
    "read_input",
    "read_parsed",
]

log = logging.getLogger("policylib.cli")

#: ``--force``: accept a task name or an adapter that the checks would refuse (with a warning).
FORCE_OPTION: Any = typer.Option(
    False,
    "--force",
    help="Accept a task that is not a Meta-World v3 task, or an adapter whose metadata names another task "
    "(a warning is logged).",
)


def client_config(
    connect: list[str] | None,
    mode: str | None,
    config_file: Path | None,
    *,
    mode_flag: str = "--zenoh-mode",
    lowlatency: bool = False,
) -> Any:
    """The zenoh config of a client-side command, from the shared options.

    :param connect: the ``--connect`` values (default: :data:`policylib.serve.zconfig.DEFAULT_ENDPOINT`).
    :param mode: the mode option's value.
    :param config_file: the ``--zenoh-config`` value.
    :param mode_flag: the mode option's name, for the message.
    :param lowlatency: the ``--lowlatency`` value.
    :raises typer.Exit: bad options (see :func:`check_zenoh_options`).
    :return: a ``zenoh.Config`` (:func:`policylib.serve.zconfig.client_config`).
    """
    check_zenoh_options(mode, config_file, mode_flag=mode_flag)
    from policylib.serve import zconfig

    return run(zconfig.client_config, connect or None, mode=mode, config_file=config_file, lowlatency=lowlatency)


@contextlib.contextmanager
def denial_log(enabled: bool) -> Iterator[None]:
    """Log zenoh's access-control denials while the block runs (``--log-denials``; nothing otherwise)."""
    if not enabled:
        yield
        return
    from policylib.serve.acllog import DenialLog

    with DenialLog():
        yield


def warn(message: str | None) -> None:
    """Print ``warning: <message>`` on stderr (what ``--force`` says when it overrides a check; nothing for ``None``)."""
    if message is None:
        return
    typer.echo(f"warning: {message}", err=True)
    log.debug("warning: %s", message)


def emit_json(obj: Any) -> None:
    """Print ``obj`` as indented JSON on stdout (what ``--json`` prints)."""
    typer.echo(json.dumps(obj, indent=2, sort_keys=True, default=str))


@contextlib.contextmanager
def progress(description: str, total: int) -> Iterator[Callable[..., None]]:
    """A rich progress bar on stderr for the block (none when stderr is not a terminal).

    Log records go through rich's handler on a terminal (:func:`setup_logging`), so they
    print above the bar instead of breaking it.

    :param description: what is counted, e.g. ``"reach-v3 episodes"``.
    :param total: the count at the end.
    :return: a context manager yielding ``advance(n=1)``.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, disable=not console.is_terminal) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n=1: bar.advance(task, n)


# ----------------------------------------------------------------------------- task names


def check_task(task: str, *, force: bool = False, forceable: bool = False, family: TaskFamily = METAWORLD_V3) -> str:
    """Refuse a task name that is not a task of ``family`` (Meta-World v3 by default), suggesting the closest names.

    :param task: the ``--task`` value.
    :param force: accept it anyway, with a warning (store and push commands: a training or
        an evaluation needs a task Meta-World knows).
    :param forceable: the command has ``--force`` (the message says so).
    :param family: the family of the base the task is for (:func:`policylib.family.family_of`).
    :raises UnknownTaskError: an unknown name without ``force`` (exit 2 through :func:`user_errors`).
    :return: ``task``.
    """
    if family.knows(task):
        return task
    if not force:
        raise UnknownTaskError(family.unknown_message(task) + (" (--force accepts it)" if forceable else ""))
    warn(f"task {task!r} is not a {family.label} task (accepted with --force)")
    return task


def read_input(path: Path) -> bytes:
    """Read an input file given on the command line (bounded; a FIFO or a device is refused).

    :param path: the file.
    :raises AdapterError: ``no such file: PATH``, or a directory.
    :raises adapters_store.BadInputFile: not a regular file, too large, or unreadable.
    :return: its bytes.
    """
    from adapters_store.readers import read_input_file

    p = Path(path)
    if not p.exists() and not p.is_symlink():
        raise AdapterError(f"no such file: {p}")
    if p.is_dir():
        raise AdapterError(f"cannot read {p}: is a directory")
    return read_input_file(p)


def read_parsed(path: Path) -> ParsedObject:
    """Read a base or adapter file given on the command line (:func:`read_input`) and parse it, once:
    what the checks of :mod:`policylib.files.checks`, the store and a push take.

    :raises AdapterError, adapters_store.BadInputFile: see :func:`read_input`.
    :raises adapters_store.InvalidObject: not a safetensors object of policylib.
    """
    from adapters_store import formats

    return formats.parse_object(read_input(path), source=str(path))
