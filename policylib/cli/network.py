"""Network commands: ``policylib robots`` (who serves) and ``policylib events`` (what happens).

Registered by :mod:`policylib.cli.app`. ``robots`` asks for the liveliness tokens of the
serving robots (``policylib/*/alive``, :func:`policylib.serve.client.serving_robots`), then
each robot's ``status``; ``events`` follows ``policylib/<robot>/events`` (``*``: every robot)
and prints one line per event (``--json``: one JSON object per line) until Ctrl-C or
``--count`` events. Both connect as the other client commands do (``--connect``,
``--zenoh-mode``, ``--zenoh-config``); a session that reaches nothing exits 3 (``robots``) or
is said to on stderr after a few seconds (``events``, which goes on waiting).
"""

from __future__ import annotations

import json
import queue
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import typer

from policylib.cli.common import client_config, emit_json, print_table
from policylib.cliopts import (
    CONNECT_OPTION,
    JSON_OPTION,
    LOG_FORMAT_OPTION,
    VERBOSE_OPTION,
    ZENOH_CONFIG_OPTION,
    ZENOH_MODE_OPTION,
    setup_logging,
)
from policylib.errors import NotReachable, ServiceError
from policylib.exitcodes import user_errors

#: Seconds after which ``events`` says that its session reaches nothing (it keeps waiting).
UNREACHED_WARNING_S = 3.0
#: Hex digits of a digest that the text output shows (``sha256:`` + 12).
SHORT_DIGEST = 12
_COLUMNS = ("robot", "active task", "adapter", "acts", "errors", "uptime", "version")


def short_digest(value: Any) -> Any:
    """``sha256:0123456789ab`` for a full digest; anything else unchanged."""
    if isinstance(value, str) and value.startswith("sha256:") and len(value) == 7 + 64:
        return value[: 7 + SHORT_DIGEST]
    return value


def _nothing_reached(session: Any, conf: Any) -> None:
    """Raise :class:`~policylib.errors.NotReachable` when the session has no router and no peer."""
    from policylib.serve import zconfig

    if not session.info.routers_zid() and not session.info.peers_zid():
        raise NotReachable(f"nothing reachable ({zconfig.describe_links(conf)}): is a robot or a router running there?")


def _warn_unreached(session: Any, conf: Any) -> bool:
    """Say on stderr that ``events`` still reaches nothing (it goes on waiting); return whether it did."""
    from policylib.serve import zconfig

    if session.info.routers_zid() or session.info.peers_zid():
        return True  # reached something: nothing to say, ever
    typer.echo(
        f"warning: nothing reachable after {UNREACHED_WARNING_S:g} s ({zconfig.describe_links(conf)}): "
        "is a robot or a router running there? still waiting; Ctrl-C stops",
        err=True,
    )
    return True


# ----------------------------------------------------------------------------- robots


def robot_rows(session: Any, timeout: float) -> list[dict[str, Any]]:
    """One row per serving robot: its status fields, or the error its status query raised.

    :param session: an open zenoh session.
    :param timeout: seconds for the liveliness query and for each status query.
    :return: the rows, by robot id.
    """
    from policylib.serve.client import PolicyClient, serving_robots

    rows = []
    for robot in serving_robots(session, timeout):
        client = PolicyClient(robot, session=session, timeout=timeout)
        try:
            st = client.status()
        except ServiceError as e:
            rows.append({"robot": robot, "error": str(e)})
            continue
        shown = st.model_dump(include={"active_task", "adapter", "base", "acts", "errors", "listeners", "version"})
        rows.append({"robot": robot, **shown, "uptime_s": round(st.uptime_s, 1)})
    return rows


def _row_cells(row: dict[str, Any]) -> list[str]:
    if "error" in row:
        return [row["robot"], f"(status failed: {row['error']})"]
    return [
        row["robot"],
        row["active_task"] or "-",
        short_digest(row["adapter"]) or "-",
        str(row["acts"]),
        str(row["errors"]),
        f"{row['uptime_s']:.0f} s",
        row["version"],
    ]


def robots_cmd(
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    timeout: float = typer.Option(2.0, "--timeout", help="Seconds to wait for the robots' answers."),
    as_json: bool = JSON_OPTION,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """List the robots that are serving (their liveliness tokens), with each one's active task and adapter."""
    setup_logging(verbose)
    conf = client_config(connect, mode, zenoh_config)
    from policylib.serve import zconfig

    with user_errors():
        with zconfig.open_session(conf) as session:
            _nothing_reached(session, conf)
            rows = robot_rows(session, timeout)
    if as_json:
        emit_json(rows)
        return
    if not rows:
        from policylib.serve.client import ACCESS_HINT, guarded

        hint = f"; {ACCESS_HINT}" if guarded(conf) else ""
        typer.echo(f"no robot is serving ({zconfig.describe_links(conf)}){hint}", err=True)
        return
    print_table([c.upper() for c in _COLUMNS], [_row_cells(r) for r in rows])  # an error row's message may overflow


# ----------------------------------------------------------------------------- events


def _value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, str):
        return str(short_digest(v)) if " " not in v else json.dumps(v)
    return json.dumps(v, default=str)


def format_event(ev: Any) -> str:
    """One line for an event: ``<local time> <robot> <event> task=... key=value ...`` (digests shortened).

    :param ev: a :class:`~policylib.serve.protocol.Event`.
    :return: the line.
    """
    when = datetime.fromtimestamp(ev.time).isoformat(timespec="milliseconds")
    fields = {"task": ev.task, **(ev.model_extra or {})}
    parts = [when, ev.robot or "-", ev.event]
    parts += [f"{k}={_value(v)}" for k, v in fields.items() if v is not None]
    return " ".join(parts)


def event_json(ev: Any) -> str:
    """An event as one line of JSON (every field, digests in full)."""
    return json.dumps(ev.model_dump(), sort_keys=True, default=str)


def events_cmd(
    robot: str = typer.Option("*", "--robot", "-r", help="Robot id whose events to print, or * for every robot."),
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    count: int | None = typer.Option(None, "--count", "-n", min=1, help="Stop after this many events."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object per event (one per line)."),
    log_format: str | None = LOG_FORMAT_OPTION,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """Print the events stream (policylib/<robot>/events), one line per event, until Ctrl-C."""
    setup_logging(verbose, fmt=log_format)
    conf = client_config(connect, mode, zenoh_config)
    from policylib.serve import zconfig
    from policylib.serve.client import events_key, subscribe_events

    received: queue.Queue[Any] = queue.Queue()
    with user_errors():
        key = events_key(robot)
        with zconfig.open_session(conf) as session:
            subscribe_events(session, received.put, robot)
            typer.echo(f"following {key} ({zconfig.describe_links(conf)}); Ctrl-C stops", err=True)
            shown, started, warned = 0, time.monotonic(), False
            try:
                while count is None or shown < count:
                    try:
                        ev = received.get(timeout=0.25)
                    except queue.Empty:
                        if not warned and time.monotonic() - started > UNREACHED_WARNING_S:
                            warned = _warn_unreached(session, conf)
                        continue
                    typer.echo(event_json(ev) if as_json else format_event(ev))
                    shown += 1
            except KeyboardInterrupt:
                pass
