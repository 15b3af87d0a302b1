"""The exit codes and the error line of every command line (``policylib``, ``policylib-supervisor``).

Exit codes
    ===  =====================================================================================
    0    success (:data:`EXIT_OK`)
    1    failure at run time: an error reply from the robot, a store that is corrupt or locked,
         an I/O error, a plan step or a verification that failed (:data:`EXIT_FAILURE`)
    2    bad usage or bad input: an unknown option or task (the robot's ``unknown_task``
         reply too), an invalid value, a file that is
         missing or not what it should be, a command whose optional dependencies are not
         installed (:data:`EXIT_USAGE`; typer's own usage errors are 2 as well)
    3    not reachable: no reply from the robot in time, no Zenoh router to connect to
         (:data:`EXIT_UNREACHABLE`)
    ===  =====================================================================================

    A training stopped by a signal exits with 128 + the signal number (130 for SIGINT, 143
    for SIGTERM) after saving its checkpoint. A command whose output pipe closes early
    (``policylib adapters show TASK | head``) stops quietly (no error line) with 1.

Every error prints exactly one line, ``error: <message>``, on stderr (:func:`fail`; typer's usage
errors too, through :class:`OneLineErrors`);
:func:`user_errors` turns the exceptions a user can cause into that line and the right code
(with ``-v`` the traceback is logged as well); :func:`run_app` is the console-script boundary.

This module needs typer and :mod:`policylib.errors` only (no torch, no zenoh): the
supervisor and the robot install use it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import sys
from collections.abc import Callable, Iterator
from typing import Any, NoReturn, TypeVar

import typer
from typer.core import TyperGroup

from policylib.errors import BadReply, ErrorCode, NotReachable, PolicylibError, ServiceError, ServiceTimeout

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3
#: Ctrl-C (128 + SIGINT), after :func:`report_interrupt` printed what was done.
EXIT_INTERRUPTED = 130

#: The optional dependency groups of ``pip install policylib[...]``: top-level module -> extra.
EXTRAS: dict[str, str] = {
    **dict.fromkeys(("torch", "stable_baselines3", "gymnasium", "metaworld", "mujoco", "matplotlib"), "train"),
    **dict.fromkeys(("tqdm", "imageio", "imageio_ffmpeg"), "train"),
    **dict.fromkeys(("psutil", "websockets", "grpc"), "bench"),
    "ray": "sweep",
    "tensorboard": "tensorboard",
}
_EXTRA_NAMES = {"train": "training", "sweep": "sweep", "bench": "benchmark", "tensorboard": "TensorBoard"}

log = logging.getLogger("policylib.cli")
T = TypeVar("T")


def fail(message: object, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: <message>`` (on one line) on stderr and exit with ``code``.

    :param message: what went wrong; whitespace runs (newlines too) become one space.
    :param code: one of the exit codes of this module.
    :raises typer.Exit: always.
    """
    typer.echo(f"error: {' '.join(str(message).split())}", err=True)
    raise typer.Exit(code)


def missing_extra(exc: BaseException) -> str | None:
    """The extra to install for an import error of an optional dependency.

    :param exc: any exception.
    :return: the extra's name (``train``, ``sweep``, ``bench``, ...), or ``None`` when ``exc``
        is not the import error of a module of :data:`EXTRAS`.
    """
    if not isinstance(exc, ImportError):
        return None
    name = getattr(exc, "name", None) or ""
    return EXTRAS.get(name.split(".")[0])


def _extra_message(extra: str) -> str:
    return f"this command needs the {_EXTRA_NAMES.get(extra, extra)} extra: pip install 'policylib[{extra}]'"


def require_extra(extra: str, modules: tuple[str, ...]) -> None:
    """Import ``modules`` now, so that a command says which extra it needs before it starts anything.

    :param extra: the extra that provides them (``train``).
    :param modules: top-level module names.
    :raises typer.Exit: :data:`EXIT_USAGE`, with the extra to install, if one does not import.
    """
    import importlib

    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as e:
            log.debug("missing optional dependency %s", name, exc_info=True)
            fail(_extra_message(missing_extra(e) or extra))


def exit_code(exc: BaseException) -> int | None:
    """The exit code for an exception a user can cause, or ``None`` for any other exception.

    :param exc: the exception.
    :return: :data:`EXIT_UNREACHABLE` for no reply or no router, :data:`EXIT_FAILURE` for an
        error reply or a run-time store or I/O failure, :data:`EXIT_USAGE` for bad input (an
        ``unknown_task`` reply too: the robot has no such task) and for a missing optional dependency.
    """
    from adapters_store import errors as se

    if missing_extra(exc) is not None:
        return EXIT_USAGE
    if isinstance(exc, NotReachable | ServiceTimeout):
        return EXIT_UNREACHABLE
    if isinstance(exc, ServiceError | BadReply):
        return EXIT_USAGE if getattr(exc, "code", None) == ErrorCode.UNKNOWN_TASK.value else EXIT_FAILURE
    zenoh = sys.modules.get("zenoh")
    if zenoh is not None and isinstance(exc, zenoh.ZError):
        return EXIT_UNREACHABLE if "unable to connect" in str(exc).lower() else EXIT_FAILURE
    bad_store_input = (se.InvalidName, se.InvalidObject, se.IncompatibleAdapter, se.UnknownTask, se.ObjectNotFound)
    if isinstance(exc, bad_store_input):
        return EXIT_USAGE
    if isinstance(exc, se.StoreError | OSError):
        return EXIT_FAILURE
    if isinstance(exc, PolicylibError | ValueError):
        return EXIT_USAGE
    return None


def error_message(exc: BaseException) -> str:
    """The one-line message of an exception: ``<file>: <reason>`` for an OS error, a Zenoh
    error without the source location zenoh appends, the extra to install for a missing
    optional dependency."""
    extra = missing_extra(exc)
    if extra is not None:
        return _extra_message(extra)
    if isinstance(exc, OSError) and exc.strerror:
        return f"{str(exc.filename) + ': ' if exc.filename else ''}{exc.strerror}"
    zenoh = sys.modules.get("zenoh")
    if zenoh is not None and isinstance(exc, zenoh.ZError):
        return re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(exc))
    return str(exc) or type(exc).__name__


#: The base of typer's usage errors (click's ``ClickException``, which typer vendors).
_USAGE_ERROR = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
#: Exceptions that end a command on purpose (an exit code, an abort, a usage error), and a
#: closed output pipe (handled quietly by :func:`run_app`).
_PASS_THROUGH = (typer.Exit, typer.Abort, _USAGE_ERROR, BrokenPipeError)


@contextlib.contextmanager
def user_errors(catch_all: bool = False) -> Iterator[None]:
    """Turn the exceptions a user can cause into :func:`fail` with :func:`exit_code`.

    :param catch_all: also turn any other exception into ``error: internal error: ...`` and
        :data:`EXIT_FAILURE` (the traceback is logged at debug level).
    :raises typer.Exit: on such an exception.
    """
    try:
        yield
    except _PASS_THROUGH:
        raise
    except Exception as e:
        code = exit_code(e)
        if code is None and not catch_all:
            raise
        log.debug("command failed", exc_info=True)
        if code is None:
            fail(f"internal error: {type(e).__name__}: {e}", EXIT_FAILURE)
        fail(error_message(e), code)


@contextlib.contextmanager
def report_interrupt(summary: Callable[[], str]) -> Iterator[None]:
    """Ctrl-C inside the block prints ``interrupted: <summary()>`` on stderr and exits 130.

    :param summary: what was done so far (the episodes run, the plan steps finished), called
        once on the interrupt.
    :raises typer.Exit: :data:`EXIT_INTERRUPTED`, on Ctrl-C.
    """
    try:
        yield
    except (KeyboardInterrupt, ImportError) as e:
        if not _interrupted(e):
            raise
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the report and the exit are not interrupted again
        typer.echo(f"interrupted: {' '.join(summary().split())}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None


def _interrupted(exc: BaseException | None) -> bool:
    """Whether ``exc`` is a Ctrl-C, or an error an extension raised because one landed in its
    initialisation (MuJoCo's import turns it into ``ImportError: initialization failed``)."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def run(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)`` inside :func:`user_errors`."""
    with user_errors():
        return fn(*args, **kwargs)


def _hide_flag_types(command: Any, ctx: Any) -> None:
    """No ``<bool>`` after a flag in help: a flag takes no value (``--json``, not ``--json true``).

    :param command: a typer command or group (its sub-commands too).
    :param ctx: the top context (its help option names are those of every sub-command's).
    """
    for param in command.get_params(ctx):
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""
    for sub in getattr(command, "commands", {}).values():
        _hide_flag_types(sub, ctx)


class OneLineErrors(TyperGroup):
    """The typer group of ``policylib`` and ``policylib-supervisor``: a usage error (an unknown
    option or command, a missing or invalid value) is one ``error: <message> (see '<command> --help')``
    line on stderr and exit code :data:`EXIT_USAGE`, not a boxed panel; flags show no value type.

    Pass it as ``typer.Typer(cls=OneLineErrors)``; it covers the sub-groups of ``add_typer`` too.
    """

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        with _one_line_usage():
            return super().make_context(*args, **kwargs)

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        _hide_flag_types(self, ctx)  # before --help can print; after typer added the completion flags
        return super().parse_args(ctx, args)

    def invoke(self, ctx: Any) -> Any:
        with _one_line_usage():
            return super().invoke(ctx)


@contextlib.contextmanager
def _one_line_usage() -> Iterator[None]:
    """Turn typer's usage errors into :func:`fail`'s line (the help of ``no_args_is_help`` passes)."""
    try:
        yield
    except _USAGE_ERROR as e:
        if type(e).__name__ == "NoArgsIsHelpError":
            raise
        ctx = getattr(e, "ctx", None)
        hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        fail(f"{e.format_message().rstrip('.')}{hint}", e.exit_code if e.exit_code else EXIT_FAILURE)


def _quiet_broken_pipe() -> NoReturn:
    """The reader of stdout went away: drop what is left and exit quietly with :data:`EXIT_FAILURE`."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
    except (OSError, ValueError):
        pass
    os._exit(EXIT_FAILURE)


def run_app(app: Callable[[], Any]) -> None:
    """Run a typer app as a console script: a closed output pipe ends it quietly, and a
    missing optional dependency anywhere in a command ends it with the extra to install.

    :param app: the typer app (or any callable that runs the command line).
    :raises SystemExit: with the command's exit code.
    """
    try:
        try:
            app()
        finally:
            sys.stdout.flush()
    except BrokenPipeError:
        _quiet_broken_pipe()
    except SystemExit as e:
        if e.code != EXIT_INTERRUPTED:
            raise
        # A Ctrl-C that landed in Python code run from C (an extension's import) leaves CPython's
        # unhandled-interrupt flag set, and the interpreter would then end by SIGINT instead of 130.
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)
    except ImportError as e:
        extra = missing_extra(e)
        if extra is None:
            raise
        log.debug("missing optional dependency", exc_info=True)
        typer.echo(f"error: {_extra_message(extra)}", err=True)
        sys.exit(EXIT_USAGE)
