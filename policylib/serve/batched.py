"""The act path of a server of several robots: one thread, and the acts that arrive together computed together.

Each robot keeps its own ``policylib/<robot>/act`` queryable, but instead of a FIFO channel and
an act thread per robot, every act queryable's callback hands its query to one shared inbox
(run on Zenoh's own receive thread: one C-level queue put, no Python thread woken per robot).
One act thread (:class:`BatchedActs`) sleeps on the inbox and, once woken, takes every act that
is waiting, at most one per robot, and computes them in one batched forward pass
(:func:`policylib.serve.batch.act_batch`: the base once for the batch, each adapter's low-rank
part on its own rows). A robot alone sees no batching window: an act that finds nothing else
waiting is computed at once, on the single-act path of :meth:`~policylib.serve.runtime.Runtime.act`.

- **Which policy.** Each row's policy is read once, from its robot's runtime, when the batch is
  assembled, and the whole action comes from it: a select on one robot, at any moment, changes
  neither another robot's action nor its own action in flight. Every reply names the task and
  adapter digest of the policy that computed it.
- **Fairness.** A batch takes at most one act per robot, in arrival order; a robot's further
  acts wait for the next batch (at most ``queue_size`` of them: beyond that, a flooding robot's
  acts are refused with ``bad_request``), so a flood of acts to one robot delays the others by
  one row per batch, not by its backlog.
- **Errors.** Each row is checked as on the single-act path (payload, size, decode, active
  task, observation shape and finiteness), and a bad row is answered with its error while the
  others of its batch are served. Rows are independent in the batched pass: a non-finite
  observation or action affects its own row only.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from policylib.errors import BadPolicyError, BadRequest
from policylib.serve import protocol
from policylib.serve.batch import act_batch
from policylib.serve.protocol import ACT

logger = logging.getLogger(__name__)

#: the most rows of one batched pass
MAX_BATCH = 256


class _Robot:
    """What the act thread keeps of one robot: its service, runtime, reply key, encoder and backlog."""

    __slots__ = ("svc", "runtime", "key", "encode", "backlog")

    def __init__(self, svc: Any) -> None:
        self.svc = svc
        self.runtime = svc.runtime
        self.key = zenoh.KeyExpr(svc.keys.act)
        self.encode = protocol.ActReplyEncoder("", "")  # replaced on the first act of each adapter
        self.backlog: deque = deque()


class BatchedActs:
    """The act thread of a server of several robots (see the module's description).

    :param queue_size: the most acts of one robot waiting behind the one being answered.
    """

    def __init__(self, queue_size: int) -> None:
        self.queue_size = int(queue_size)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._waiting: deque[_Robot] = deque()  # robots with a backlog, in the order they queued
        self.thread = threading.Thread(target=self._loop, name="policylib-acts", daemon=True)
        self.batches = 0  # batched passes (two or more rows)
        self.rows = 0  # acts answered on batched passes

    def handler(self, svc: Any) -> zenoh.handlers.Callback:
        """The act queryable handler of one robot: its queries go to the shared inbox.

        :param svc: the robot's :class:`~policylib.serve.robot.RobotService`.
        """
        put, robot = self._inbox.put, _Robot(svc)

        def on_query(query: Any) -> None:
            put((robot, query))

        return zenoh.handlers.Callback(on_query, indirect=False)

    def start(self) -> None:
        self.thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """End the act thread (after the session closed) and wait for it."""
        self._inbox.put(None)
        if self.thread.is_alive():
            self.thread.join(timeout)
        logger.info("answered %d acts in %d batched passes", self.rows, self.batches)

    # -- the loop ----------------------------------------------------------------------
    def _take(self) -> list[tuple[_Robot, Any]] | None:
        """The next batch: every waiting act, at most one per robot (oldest first); ``None`` once closed.

        Sleeps only when no robot has a backlog and the inbox is empty.
        """
        inbox = self._inbox
        items = [] if self._waiting else [inbox.get()]
        while True:
            try:
                items.append(inbox.get_nowait())
            except queue.Empty:
                break
        if None in items:
            return None
        for robot, q in items:
            if not robot.backlog:
                self._waiting.append(robot)
            robot.backlog.append(q)
        batch, waiting = [], self._waiting
        for _ in range(min(len(waiting), MAX_BATCH)):
            robot = waiting.popleft()
            batch.append((robot, robot.backlog.popleft()))
            if robot.backlog:
                self._shed(robot)
                waiting.append(robot)
        return batch

    def _shed(self, robot: _Robot) -> None:
        """Refuse the acts of a robot beyond ``queue_size`` waiting ones (newest first)."""
        while len(robot.backlog) > self.queue_size:
            q = robot.backlog.pop()
            exc = BadRequest(
                f"robot {robot.svc.robot} has more than {self.queue_size} acts waiting; this one is refused"
            )
            robot.svc._reply_error(q, exc, ACT)
            q.drop()

    def _loop(self) -> None:
        np.seterr(invalid="ignore")  # this thread only: a NaN/Inf obs is an error reply, not also a warning
        while True:
            batch = self._take()
            if batch is None:
                return
            try:
                self._answer(batch)
            except Exception as e:  # never let the thread die: every query of the batch gets an answer
                logger.error("internal error answering a batch of %d acts: %s", len(batch), e, exc_info=e)
                for robot, q in batch:
                    robot.svc._reply_error(q, e, ACT)
            finally:
                for _, q in batch:
                    q.drop()

    def _answer(self, batch: list[tuple[_Robot, Any]]) -> None:
        """Check, compute and reply every act of one batch."""
        t0 = time.perf_counter()
        if len(batch) == 1:
            robot, q = batch[0]
            try:
                obs, seq, task = _decode(q)
                r = robot.runtime.act(obs, task)
                self._reply(robot, q, r.task, r.digest, r.action, seq, t0)
            except Exception as e:
                robot.svc._reply_error(q, e, ACT)
            return
        rows = []
        for robot, q in batch:
            try:
                obs, seq, task = _decode(q)
                rows.append((robot, q, seq, robot.runtime.check(obs, task), obs))
            except Exception as e:
                robot.svc._reply_error(q, e, ACT)
        if not rows:
            return
        self.batches += 1
        self.rows += len(rows)
        actions = act_batch([r[3].digest for r in rows], [r[3].actor for r in rows], np.stack([r[4] for r in rows]))
        finite = np.isfinite(actions).all(axis=1)
        for (robot, q, seq, p, _obs), action, ok in zip(rows, actions, finite, strict=True):
            if not ok:
                exc = BadPolicyError(
                    f"the policy of {p.task} ({p.digest}) computed a non-finite action; it is not sent"
                )
                robot.svc._reply_error(q, exc, ACT)
                continue
            try:
                self._reply(robot, q, p.task, p.digest, action, seq, t0)
            except Exception as e:
                robot.svc._reply_error(q, e, ACT)

    @staticmethod
    def _reply(robot: _Robot, q: Any, task: str, digest: str, action: np.ndarray, seq: int | None, t0: float) -> None:
        """Reply one action (counted first, as on the single-robot path) and record its server-side time."""
        encode = robot.encode
        if digest is not encode.adapter or task is not encode.task:
            encode = robot.encode = protocol.ActReplyEncoder(task, digest)
        svc = robot.svc
        served = svc.served
        n = served[ACT]
        served[ACT] = n + 1
        try:
            q.reply(robot.key, encode(action, seq))
        except BaseException:
            served[ACT] = n
            raise
        ring = svc._act_times
        ring[n & (len(ring) - 1)] = time.perf_counter() - t0


def _decode(q: Any) -> tuple[np.ndarray, int | None, str | None]:
    """The ``(obs, seq, task)`` of an act query.

    :raises BadRequest, TooLarge, BadObservation: as on the single-robot path.
    """
    payload = q.payload
    if payload is None:
        raise BadRequest('act needs a payload: {"obs": <float32 bin>}')
    if len(payload) > protocol.MAX_PAYLOAD[ACT]:
        protocol.check_size(ACT, len(payload))
    return protocol.decode_act(payload.to_bytes())


__all__ = ["MAX_BATCH", "BatchedActs"]
