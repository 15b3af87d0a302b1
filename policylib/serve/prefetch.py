"""``prefetch``: load and verify adapters into a robot's cache ahead of a select, never swapping.

:func:`prefetch` answers the ``prefetch`` queryable (``{"tasks": [...]}``). For each task, in order:

1. with ``serve --registry``, the registry step of a select
   (:meth:`~policylib.serve.registry_select.RegistrySelect.resolve`): a task the robot lacks, or
   holds at an older adapter than the registry's ref, is fetched (bounded chunks, one deadline),
   checked as ``adapters/add`` checks, checked against the trust policy, and stored whole;
2. the checks of a select (:meth:`~policylib.serve.runtime.Runtime.prefetch`: the store's digest
   check, the base, the trust policy), then the adapter goes into the cache.

The active task never changes: nothing here takes the robot's select lock or touches its active
policy, so acts keep being served by the adapter that was active. A task that fails gets its
typed error code in its result (``unknown_task``, ``corrupt_adapter``, ``registry_unreachable``,
...) and the others are still prefetched; the reply names the active task and adapter as they
are after the prefetch. The next select of a prefetched task is a cache hit (its reply says
``"cached": true``) unless the cache evicted it meanwhile (its byte budget: ``serve --cache-mb``).
"""

from __future__ import annotations

import logging
from typing import Any

from policylib.serve import protocol

logger = logging.getLogger(__name__)

__all__ = ["prefetch", "prefetch_one"]


def prefetch_one(service: Any, task: str) -> protocol.PrefetchResult:
    """Prefetch one task on ``service``'s robot (a :class:`~policylib.serve.robot.RobotService`).

    :return: the result: digest and source, or the error's wire code and message (never raises
        for a task that cannot be prefetched).
    """
    runtime, via = service.runtime, service.registry_select
    registry, fetched = None, False
    try:
        if via is not None:
            registry, fetched = via.resolve(service, task)
        name, digest, cached = runtime.prefetch(task)
    except Exception as e:
        code = protocol.code_of(e)
        if code == protocol.ErrorCode.INTERNAL.value:
            logger.error("prefetch of %s on robot %s: %s", task, service.robot, e, exc_info=e)
        else:
            logger.info("prefetch of %s on robot %s refused: %s", task, service.robot, e)
        return protocol.PrefetchResult(task=task, ok=False, error=code, message=protocol.error_message(e))
    source = "fetched" if fetched else "cached" if cached else "loaded"
    logger.info("robot %s prefetched %s (%s, %s)", service.robot, name, digest, source)
    return protocol.PrefetchResult(task=task, ok=True, adapter=digest, source=source, registry=registry)


def prefetch(service: Any, request: protocol.PrefetchRequest) -> protocol.PrefetchReply:
    """Answer a ``prefetch`` request: one result per task, then the (unchanged) active task and adapter."""
    results = [prefetch_one(service, task) for task in request.tasks]
    active = service.runtime.active
    task, adapter = (active.task, active.digest) if active is not None else (None, None)
    return protocol.PrefetchReply(results=results, active_task=task, adapter=adapter)
