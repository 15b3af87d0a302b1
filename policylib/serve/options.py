"""What the robots of one server share: :class:`ServiceOptions`, given to each
:class:`~policylib.serve.robot.RobotService` instead of the server itself."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    import zenoh

    from adapters_store import Store
    from policylib.serve.trustcheck import AdapterTrust

#: Capacity of each queryable's FIFO channel (queries beyond it wait in zenoh).
QUEUE_SIZE = 256


class Links(NamedTuple):
    """The session's links, as ``status`` reports them."""

    #: the endpoints the session listens on
    listeners: list[str]
    #: routers and peers the session is connected to
    routers: int
    peers: int
    #: seconds since the server started serving
    uptime_s: float


@dataclass(frozen=True)
class ServiceOptions:
    """What one robot's service shares with the others of its server.

    :param store: the store (``adapters/add`` writes there; ``status`` lists its tasks).
    :param trust: the trust policy (:class:`~policylib.serve.trustcheck.AdapterTrust`).
    :param config: the session's zenoh config.
    :param robots: every robot the process serves.
    :param links: the session's links, asked at each ``status``.
    :param poll_us: busy-poll window of the act thread, in µs (:class:`QueryPoller`).
    :param spin_backoff: the act thread's polling backs off under contention.
    :param queue_size: capacity of each queryable's FIFO channel.
    :param warm_ahead_us: warm the act path this long before a robot's next act is due, in µs
        (:class:`~policylib.serve.actwait.WarmPoller`; 0: off).
    :param library_marks: the shipped library's below-bar marks, by adapter digest
        (:func:`policylib.library.marks.below_bar_adapters`).
    """

    store: Store
    trust: AdapterTrust
    config: zenoh.Config
    robots: tuple[str, ...]
    links: Callable[[], Links]
    poll_us: float = 0.0
    spin_backoff: bool = True
    queue_size: int = QUEUE_SIZE
    warm_ahead_us: float = 0.0
    library_marks: Mapping[str, Any] = field(default_factory=dict)
