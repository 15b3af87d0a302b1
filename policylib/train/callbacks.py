"""What the learn loop does between rollouts, as SB3 callbacks, and the stop-on-signal latch."""

from __future__ import annotations

import logging
import signal
from collections.abc import Callable, Mapping
from types import FrameType, TracebackType
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

logger = logging.getLogger(__name__)


class SignalLatch:
    """SIGINT/SIGTERM latch: the first signal asks training to stop after a checkpoint.

    A context manager; outside the main thread (where Python cannot install handlers) it
    does nothing.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> SignalLatch:
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        logger.warning(
            "received %s: stopping after the current step and saving a checkpoint", signal.Signals(signum).name
        )
        self.signum = signum

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


class EvalCheckpointCallback(BaseCallback):
    """Evaluate and checkpoint between rollouts; stop on success or on a signal.

    At the start of each rollout (SB3's ``_on_rollout_start`` hook), if ``due(num_timesteps)``,
    it calls ``evaluate()`` (True once the task is solved), records ``scalars()`` through SB3's
    logger (``self.logger``: TensorBoard, CSV, the stdout table, whichever the run configures)
    and writes them out at the current step, then calls ``checkpoint()``. Every step
    (``_on_step``) it tells SB3 to stop once the run is solved and ``early_stop`` is on, or a
    signal arrived.

    :param due: whether an evaluation is due at a step count.
    :param evaluate: run one evaluation; True if it reached the success threshold.
    :param checkpoint: save a checkpoint.
    :param scalars: the last evaluation's scalars (``eval/success``, ...); ``None``: none recorded.
    :param stop: the signal latch.
    :param early_stop: stop once an evaluation reaches the threshold.
    :param solved: the run was solved before this session (nothing left to learn).
    """

    def __init__(
        self,
        due: Callable[[int], bool],
        evaluate: Callable[[], bool],
        checkpoint: Callable[[], None],
        stop: SignalLatch,
        *,
        early_stop: bool,
        solved: bool = False,
        scalars: Callable[[], Mapping[str, float]] | None = None,
    ) -> None:
        super().__init__()
        self._due, self._evaluate, self._checkpoint, self._scalars = due, evaluate, checkpoint, scalars
        self.stop, self.early_stop, self.solved = stop, early_stop, solved

    def _on_rollout_start(self) -> None:
        if self.solved or not self._due(self.num_timesteps):
            return
        reached = self._evaluate()
        self.solved = self.early_stop and reached
        if self._scalars is not None:
            for key, value in self._scalars().items():
                self.logger.record(key, value)
            self.logger.dump(step=self.num_timesteps)  # now: a solved run stops before SB3's next dump
        self._checkpoint()

    def _on_step(self) -> bool:
        return not (self.solved or self.stop.signum is not None)
