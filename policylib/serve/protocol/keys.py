"""Key expressions and limits of the wire contract: the one place that names them.

Key expressions (``<robot>`` is a robot id, see :func:`validate_robot`)::

    policylib/<robot>/act            queryable     act request -> act reply
    policylib/<robot>/select         queryable     {"task"} -> {"task", "adapter", "select_ms", "cached"}
    policylib/<robot>/status         queryable     {} -> status reply
    policylib/<robot>/adapters/add   queryable     {"task", "adapter", "digest"?} -> {"task", "adapter", "existed"}
    policylib/<robot>/prefetch       queryable     {"tasks": [...]} -> {"results": [...], "active_task", "adapter"}
    policylib/<robot>/events         publication   the server's event maps ({"event": ..., ...})
    policylib/<robot>/events/controller  publication   the controller's event maps (episode reports)
    policylib/<robot>/alive          liveliness token of a serving robot (see :func:`liveliness_key`)

Every request payload is checked against its endpoint's size limit (:data:`MAX_PAYLOAD`)
before it is unpacked.
"""

from __future__ import annotations

import re

from policylib.errors import BadRequest
from policylib.spec import DEFAULT_ROBOT

#: Version of the wire contract (reported by ``status``; bumped on incompatible changes).
PROTOCOL_VERSION = 1
#: First chunk of every key expression.
KEY_PREFIX = "policylib"
#: Robot ids: one key-expression chunk without wildcards or special characters.
ROBOT_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")

# --------------------------------------------------------------------------- endpoints

ACT = "act"
SELECT = "select"
STATUS = "status"
ADD = "adapters/add"
#: Load and verify adapters into the cache without changing the active task.
PREFETCH = "prefetch"
EVENTS = "events"
#: Where the controller publishes its events (the access control gives it this key only, so a
#: controller cannot publish on the server's ``events``).
CONTROLLER_EVENTS = "events/controller"
#: The event kinds only the server emits; a subscriber ignores them on :data:`CONTROLLER_EVENTS`.
SERVER_EVENTS = frozenset({"started", "stopped", "task_selected", "task_switched", "adapter_added", "error"})
#: What a select publishes: ``task_selected``, then ``task_switched``, its older name, for one release.
SELECTED_EVENTS = ("task_selected", "task_switched")
#: The key suffix of a serving robot's liveliness token.
ALIVE = "alive"
#: The queryable endpoints (key suffixes), in documentation order.
QUERYABLES = (ACT, SELECT, STATUS, ADD, PREFETCH)

# --------------------------------------------------------------------------- limits

KiB = 1024
MiB = 1024 * KiB
#: Largest accepted request payload per endpoint (and for event publications), checked before unpacking.
MAX_PAYLOAD: dict[str, int] = {
    ACT: 64 * KiB,
    SELECT: 64 * KiB,
    STATUS: 64 * KiB,
    ADD: 16 * MiB,
    PREFETCH: 64 * KiB,
    EVENTS: 64 * KiB,
    CONTROLLER_EVENTS: 64 * KiB,
}
#: Longest observation accepted by the decoder (the runtime then checks the exact size).
MAX_OBS_VALUES = 1024
#: Longest string field (error messages are truncated to it).
MAX_STR = 1024
#: Longest task name in a message (the store's task names are at most this long).
MAX_TASK_LEN = 128
#: Most tasks one ``prefetch`` request names.
MAX_PREFETCH_TASKS = 16

# --------------------------------------------------------------------------- keys


def validate_robot(robot: object, error: type[Exception] = BadRequest) -> str:
    """Return ``robot`` if it is a valid robot id (one key chunk, no wildcards).

    :param robot: the candidate robot id.
    :param error: the exception raised otherwise (a configuration's robot id: ``ConfigError``).
    :raises BadRequest: otherwise (or ``error``).
    :return: ``robot``.
    """
    if not isinstance(robot, str) or not ROBOT_PATTERN.fullmatch(robot):
        raise error(f"invalid robot id {robot!r}: must match {ROBOT_PATTERN.pattern}")
    return robot


def key(robot: str, endpoint: str) -> str:
    """The key expression of ``endpoint`` (``act``, ``select``, ...) for ``robot``.

    >>> key("robot0", "adapters/add")
    'policylib/robot0/adapters/add'

    :param robot: a robot id.
    :param endpoint: one of the keys of :data:`MAX_PAYLOAD`.
    :raises ValueError: an unknown endpoint.
    :raises BadRequest: an invalid robot id.
    :return: the key expression.
    """
    if endpoint not in MAX_PAYLOAD:
        raise ValueError(f"unknown endpoint {endpoint!r}; expected one of {', '.join(MAX_PAYLOAD)}")
    return f"{KEY_PREFIX}/{validate_robot(robot)}/{endpoint}"


def liveliness_key(robot: str) -> str:
    """The key expression of the liveliness token a server declares for ``robot``.

    >>> liveliness_key("robot0")
    'policylib/robot0/alive'

    :param robot: a robot id.
    :raises BadRequest: an invalid robot id.
    :return: ``policylib/<robot>/alive``.
    """
    return f"{KEY_PREFIX}/{validate_robot(robot)}/{ALIVE}"


class Keys:
    """All key expressions of one robot.

    :param robot: the robot id.
    :raises BadRequest: an invalid robot id.
    :ivar act, select, status, add, prefetch, events: the endpoints' key expressions.
    :ivar controller_events: where the controller publishes its events.
    :ivar alive: the liveliness token's key expression.
    """

    __slots__ = ("robot", "act", "select", "status", "add", "prefetch", "events", "controller_events", "alive")

    def __init__(self, robot: str = DEFAULT_ROBOT) -> None:
        self.robot = validate_robot(robot)
        self.act = key(robot, ACT)
        self.select = key(robot, SELECT)
        self.status = key(robot, STATUS)
        self.add = key(robot, ADD)
        self.prefetch = key(robot, PREFETCH)
        self.events = key(robot, EVENTS)
        self.controller_events = key(robot, CONTROLLER_EVENTS)
        self.alive = liveliness_key(robot)

    def __repr__(self) -> str:
        return f"Keys({self.robot!r})"
