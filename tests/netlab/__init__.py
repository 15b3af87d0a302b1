"""The network lab of the tests: namespaces on a bridge, partitions, and a TCP fault proxy.

See docs/architecture.md, "Testing: the network lab". ``tests/`` is on ``sys.path`` in the
test suite, so tests import it as ``netlab``.
"""

from .lab import TAG_ENV, Host, Lab, LabError, pause, require_lab, resume, sweep_stale, unavailable_reason
from .nsenter import enter_netns, in_netns
from .proxy import FaultProxy, LinkFaults, ProxyStats

__all__ = [
    "TAG_ENV",
    "FaultProxy",
    "Host",
    "Lab",
    "LabError",
    "LinkFaults",
    "ProxyStats",
    "enter_netns",
    "in_netns",
    "pause",
    "require_lab",
    "resume",
    "sweep_stale",
    "unavailable_reason",
]
