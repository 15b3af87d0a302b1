"""The option vocabulary and the logging set-up shared by ``policylib`` and ``policylib-supervisor``.

One name per meaning across every command: ``--robot/-r``, ``--connect/-e``, ``--zenoh-mode``
(also ``--mode`` where ``--mode`` means nothing else), ``--zenoh-config``, ``-v/--verbose``,
``--json``. The exit codes and the error line are :mod:`policylib.exitcodes`.

This module needs typer (and rich on a terminal) only: the supervisor and the robot install use it.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

import typer

from policylib.exitcodes import fail
from policylib.spec import DEFAULT_ROBOT

__all__ = [
    "DEFAULT_ROBOT",
    "ZENOH_MODES",
    "ROBOT_HELP",
    "ROBOT_OPTION",
    "CONNECT_OPTION",
    "ZENOH_MODE_OPTION",
    "ZENOH_CONFIG_OPTION",
    "VERBOSE_OPTION",
    "JSON_OPTION",
    "LOWLATENCY_OPTION",
    "LOG_FORMAT_OPTION",
    "LOG_FORMAT_ENV",
    "JsonFormatter",
    "log_format",
    "zenoh_mode_option",
    "check_zenoh_options",
    "setup_logging",
]

ZENOH_MODES = ("peer", "client")

ROBOT_HELP = "Robot id: the <robot> chunk of the key expressions policylib/<robot>/..."
CONNECT_HELP = "Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447."
ZENOH_MODE_HELP = (
    "Zenoh session mode: peer or client (then --connect a router). Default: the --zenoh-config file's mode, else peer."
)
ZENOH_CONFIG_HELP = "A zenoh JSON5 config file, loaded first; the other options override it."
JSON_HELP = "Print machine-readable JSON on stdout."
LOWLATENCY_HELP = (
    "Use zenoh's low-latency unicast transport (QoS off). Both ends must ask for it: a link with only one "
    "end set connects over zenoh's default transport, without QoS."
)

#: ``--robot/-r``.
ROBOT_OPTION: Any = typer.Option(DEFAULT_ROBOT, "--robot", "-r", help=ROBOT_HELP)
#: ``--connect/-e`` (repeatable).
CONNECT_OPTION: Any = typer.Option(None, "--connect", "-e", help=CONNECT_HELP)
#: ``--zenoh-mode`` (also ``--mode`` on the commands whose ``--mode`` means nothing else).
ZENOH_MODE_OPTION: Any = typer.Option(None, "--zenoh-mode", "--mode", help=ZENOH_MODE_HELP)
#: ``--zenoh-config FILE``.
ZENOH_CONFIG_OPTION: Any = typer.Option(None, "--zenoh-config", help=ZENOH_CONFIG_HELP)
#: ``-v/--verbose``.
VERBOSE_OPTION: Any = typer.Option(False, "--verbose", "-v", help="Debug logging.")
#: Environment variable that selects the log format of every command (``text`` or ``json``).
LOG_FORMAT_ENV = "POLICYLIB_LOG_FORMAT"
LOG_FORMATS = ("text", "json")
LOG_FORMAT_OPTION: Any = typer.Option(
    None,
    "--log-format",
    help=f"Log lines on stderr: text, or json (one JSON object a line: time, level, logger, message). "
    f"Default: ${LOG_FORMAT_ENV}, else text.",
)


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ``time`` (ISO 8601, UTC), ``level``, ``logger``, ``message`` (and ``exception``)."""

    def format(self, record: logging.LogRecord) -> str:
        import datetime as _dt

        doc = {
            "time": _dt.datetime.fromtimestamp(record.created, _dt.timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, ensure_ascii=False)


def log_format(value: str | None = None) -> str:
    """The log format: ``value``, else ``$POLICYLIB_LOG_FORMAT``, else ``text``.

    :raises typer.Exit: not one of :data:`LOG_FORMATS` (exit 2, one ``error:`` line).
    """
    chosen = (value or os.environ.get(LOG_FORMAT_ENV) or "text").strip().lower()
    if chosen not in LOG_FORMATS:
        source = "--log-format" if value else f"${LOG_FORMAT_ENV}"
        fail(f"{source} must be text or json, got {chosen!r}")
    return chosen


#: ``--json``.
JSON_OPTION: Any = typer.Option(False, "--json", help=JSON_HELP)
#: ``--lowlatency``.
LOWLATENCY_OPTION: Any = typer.Option(False, "--lowlatency", help=LOWLATENCY_HELP)
LOG_DENIALS_OPTION: Any = typer.Option(
    False,
    "--log-denials",
    help="Log each message the session's access control denies (who, what, which key), once per 10 s "
    "with a count of the repeats. Zenoh then traces every ACL decision: off unless asked.",
)


def zenoh_mode_option(*names: str, help: str = ZENOH_MODE_HELP) -> Any:
    """The zenoh mode option under other names (``finetune``, whose ``--mode`` is the training mode).

    :param names: option names, e.g. ``"--zenoh-mode"``.
    :param help: help text.
    :return: the typer option.
    """
    return typer.Option(None, *names, help=help)


def check_zenoh_options(mode: str | None, config_file: Path | None, *, mode_flag: str = "--zenoh-mode") -> None:
    """Refuse a zenoh mode other than peer/client and a config file that does not exist.

    :param mode: the mode option's value.
    :param config_file: the ``--zenoh-config`` value.
    :param mode_flag: the mode option's name, for the message.
    :raises typer.Exit: :data:`~policylib.exitcodes.EXIT_USAGE`, after the error line.
    """
    if mode not in (None, *ZENOH_MODES):
        fail(f"{mode_flag} must be peer or client, got {mode!r}")
    if config_file is not None and not Path(config_file).exists():
        fail(f"--zenoh-config {config_file}: no such file")


def setup_logging(verbose: bool = False, level: int = logging.INFO, fmt: str | None = None) -> None:
    """Configure the root logger once (later calls change nothing).

    With the ``json`` format (``fmt``, else ``$POLICYLIB_LOG_FORMAT``) every record is one JSON
    object a line on stderr (:class:`JsonFormatter`). Else, on a terminal the records go through
    rich's ``RichHandler`` on stderr, which keeps progress bars intact; otherwise (a log file, a
    pipe) one plain line per record: ``<time> <LEVEL> <logger>: <message>``.

    :param verbose: log at DEBUG level.
    :param level: the level without ``verbose``.
    :param fmt: ``text`` or ``json`` (default: :func:`log_format`).
    """
    if log_format(fmt) == "json":
        handler: logging.Handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonFormatter())
    elif sys.stderr.isatty():
        from rich.console import Console
        from rich.logging import RichHandler

        handler = RichHandler(console=Console(stderr=True), show_path=False)
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=logging.DEBUG if verbose else level, handlers=[handler])
