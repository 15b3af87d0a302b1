"""Evaluation episodes as ``policylib eval`` runs them: a start line, a progress bar, and on
Ctrl-C the episodes done (their success rate and Wilson interval), exit 130."""

from __future__ import annotations

from typing import Any

import typer

from policylib.cli.common import progress
from policylib.exitcodes import report_interrupt, run
from policylib.stats import wilson_interval


def partial_eval(task: str, done: list[bool], episodes: int) -> str:
    """What an interrupted evaluation ran: the episodes done, their success rate and interval.

    :param task: the task evaluated.
    :param done: each finished episode's success.
    :param episodes: the episodes asked for.
    :return: one line.
    """
    if not done:
        return f"{task}: no episode finished of {episodes}"
    lo, hi = wilson_interval(sum(done), len(done))
    return (
        f"{task}: {len(done)} of {episodes} episodes done, success {sum(done) / len(done):.2%} "
        f"({sum(done)}/{len(done)}), 95% Wilson [{lo:.2%}, {hi:.2%}]"
    )


def run_episodes(actor: Any, task: str, episodes: int, description: str, **kwargs: Any) -> Any:
    """:func:`policylib.train.evaluate.evaluate` of ``actor`` with a start line and a progress bar on stderr.

    :param actor: the policy's action function.
    :param task: the task.
    :param episodes: episodes to run.
    :param description: what is evaluated (the start line names it).
    :param kwargs: the other arguments of ``evaluate`` (``seed``, ``gym_env``, ``video``).
    :raises typer.Exit: 130 on Ctrl-C, after the ``interrupted: ...`` line of the episodes done.
    :return: the :class:`~policylib.train.evaluate.EvalResult`.
    """
    from policylib.train.evaluate import evaluate

    done: list[bool] = []
    with report_interrupt(lambda: partial_eval(task, done, episodes)), progress(f"{task} episodes", episodes) as bar:

        def on_episode(success: bool) -> None:
            done.append(success)
            bar()

        typer.echo(f"evaluating {description} on {task}: {episodes} episodes", err=True)
        return run(evaluate, actor, task, episodes=episodes, on_episode=on_episode, **kwargs)
