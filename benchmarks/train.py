"""``policylib bench train``: each rollout backend against raw simulation, and one PPO update, LoRA and full.

The rows, measured in one run in interleaved blocks of ``block_steps`` steps of all envs
(the order rotates every round, so every row sees the same load):

- **raw sim**: the training envs (SB3's ``DummyVecEnv`` over the task's Meta-World envs)
  stepped with uniformly random actions; no policy, no normalization;
- for a LoRA fine-tune of rank ``r`` and for the full fine-tune, each rollout backend of
  :data:`~policylib.train.config.ROLLOUT_BACKENDS`: ``sb3`` is SB3's ``collect_rollouts`` over
  SB3's ``VecNormalize`` (the torch policy, actor and critic, every step); ``numpy`` is
  :class:`~policylib.train.rollout.RolloutPPO` over :class:`~policylib.train.vecnorm.LeanVecNormalize`.

Every block is timed in wall-clock seconds and in CPU seconds of this process (all its
threads); a row's ratio to raw simulation is the median over rounds of the ratio within a
round. Then one PPO update of each configuration is timed ``repeats`` times on a full rollout,
the configurations alternating.
The section ``<!-- bench:train:start -->`` of ``docs/benchmarks.md`` gets the table; it states
the machine and its load at the start.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import BENCH_MD, machine_info, machine_note, md_table, print_table
from benchmarks.render import publish
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

#: Targets: one LoRA update at most this share of a full one; a LoRA rollout at least this share of raw simulation.
TARGET_UPDATE_RATIO = 0.8
TARGET_ROLLOUT_RATIO = 0.8
CONFIGS = ("lora", "full")
BACKENDS = ("sb3", "numpy")
#: Steps of all envs per timed block (x 4 envs: 2,048 env steps).
BLOCK_STEPS = 512
RAW = "raw"

Timing = tuple[float, float]  # (wall seconds, CPU seconds)


def _timed(fn: Callable[[], Any]) -> Timing:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def _raw_row(task: str, n_envs: int, block_steps: int, seed: int) -> Callable[[], Timing]:
    """A block of raw simulation: the training envs stepped with uniformly random actions."""
    from policylib.train.envs import make_train_vec_env

    venv = make_train_vec_env(task, n_envs, seed)
    venv.reset()
    space = venv.action_space
    rng = np.random.default_rng(seed)

    def block() -> Timing:
        acts = rng.uniform(space.low, space.high, size=(block_steps, n_envs, *space.shape)).astype(space.dtype)

        def run() -> None:
            for a in acts:
                venv.step(a)

        return _timed(run)

    return block


def _started_model(task: str, hp: Any, r: int | None, backend: str, seed: int) -> tuple[Any, Any]:
    """A model of the configuration (LoRA of rank ``r``, or full) and backend, set up as ``learn`` does."""

    from policylib.lora.config import LoraConfig
    from policylib.train.envs import make_vec_normalize
    from policylib.train.model import build_ppo, ready_for_rollouts

    venv = make_vec_normalize(task, hp, seed, lean=backend == "numpy")
    lora = None if r is None else LoraConfig(r=r)
    model = build_ppo(hp, venv, lora_config=lora, seed=seed, rollout_backend=backend)  # type: ignore[arg-type]
    return model, ready_for_rollouts(model, 10**9)


def _rollout_row(task: str, hp: Any, r: int | None, backend: str, block_steps: int, seed: int) -> Callable[[], Timing]:
    """A block of rollout: ``collect_rollouts`` of ``block_steps`` steps (the buffer holds exactly one block)."""
    model, callback = _started_model(task, hp.model_copy(update={"n_steps": block_steps}), r, backend, seed)
    return lambda: _timed(lambda: model.collect_rollouts(model.env, callback, model.rollout_buffer, block_steps))


def row_name(cfg: str, backend: str) -> str:
    """The key of a rollout row in the figures: ``<config>-<backend>`` (``raw`` for raw simulation)."""
    return f"{cfg}-{backend}"


def measure_rollouts(task: str, hp: Any, r: int, rounds: int, block_steps: int) -> dict[str, list[Timing]]:
    """Time every row ``rounds`` times in interleaved blocks (see the module docstring).

    :return: row name -> one ``(wall, cpu)`` timing per round, in round order.
    """
    rows: dict[str, Callable[[], Timing]] = {RAW: _raw_row(task, hp.n_envs, block_steps, seed=0)}
    for cfg in CONFIGS:
        for backend in BACKENDS:
            rows[row_name(cfg, backend)] = _rollout_row(
                task, hp, r if cfg == "lora" else None, backend, block_steps, seed=0
            )
    for block in rows.values():  # warm-up: caches, lazy imports, first allocations
        block()
    names = list(rows)
    times: dict[str, list[Timing]] = {n: [] for n in names}
    for k in range(rounds):
        for name in names[k % len(names) :] + names[: k % len(names)]:
            times[name].append(rows[name]())
        logger.info("bench train: round %d/%d done", k + 1, rounds)
    return times


def measure_updates(task: str, hp: Any, r: int, repeats: int) -> dict[str, list[Timing]]:
    """One PPO update (``n_epochs`` over a full rollout) per configuration, ``repeats`` times, interleaved.

    :return: configuration -> one ``(wall, cpu)`` timing per repeat.
    """
    models = {}
    for cfg in CONFIGS:
        model, callback = _started_model(task, hp, r if cfg == "lora" else None, "numpy", seed=0)
        model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        models[cfg] = model
    out: dict[str, list[Timing]] = {cfg: [] for cfg in CONFIGS}
    for _ in range(repeats):
        for cfg, model in models.items():
            out[cfg].append(_timed(model.train))
    return out


def summarize(times: dict[str, list[Timing]], update_s_per_step: dict[str, float], steps: int) -> dict[str, Any]:
    """The figures of the rows: env-steps/s (wall and per CPU second) and the ratios to raw simulation.

    :param times: from :func:`measure_rollouts`.
    :param update_s_per_step: a configuration's median update time divided by the steps it learns from.
    :param steps: env steps per block.
    :return: row name -> ``fps_wall`` / ``fps_cpu`` (percentiles and range over blocks), ``ratio_wall`` /
        ``ratio_cpu``, and for a rollout row ``train_fps`` (rollout + update, wall clock, as in training).
    """
    raw = times[RAW]
    rows: dict[str, Any] = {}
    for name, ts in times.items():
        wall, cpu = [steps / w for w, _ in ts], [steps / c for _, c in ts]
        row: dict[str, Any] = {
            "fps_wall": dict(percentiles(wall), min=min(wall), max=max(wall)),
            "fps_cpu": dict(percentiles(cpu), min=min(cpu), max=max(cpu)),
            "ratio_wall": float(np.median([rw / w for (w, _), (rw, _) in zip(ts, raw, strict=True)])),
            "ratio_cpu": float(np.median([rc / c for (_, c), (_, rc) in zip(ts, raw, strict=True)])),
        }
        cfg = name.split("-")[0]
        if cfg in update_s_per_step:
            row["train_fps"] = 1.0 / (1.0 / row["fps_wall"]["p50"] + update_s_per_step[cfg])
        rows[name] = row
    return rows


def bench_train(
    task: str = "drawer-open-v3",
    repeats: int = 3,
    r: int = 8,
    out_md: Path = BENCH_MD,
    threads: int = 1,
    *,
    rounds: int = 6,
    block_steps: int = BLOCK_STEPS,
    show: bool = True,
) -> dict[str, Any]:
    """Rollout env-steps/s of each backend (LoRA and full) against raw simulation, and one PPO update's time.

    :param task: the Meta-World task.
    :param repeats: PPO update repeats per configuration.
    :param r: LoRA ``r`` of the LoRA configuration.
    :param out_md: the document whose ``train`` section is replaced.
    :param threads: torch threads.
    :param rounds: interleaved rounds (one block of every row per round).
    :param block_steps: steps of all envs per block.
    :param show: print the table on the console.
    :return: the figures (the keys of the generated table).
    """
    import torch

    from policylib.train.hyperparams import load_hyperparams

    torch.set_num_threads(threads)
    hp = load_hyperparams(task)
    info = machine_info()
    times = measure_rollouts(task, hp, r, rounds, block_steps)
    update_s = measure_updates(task, hp, r, repeats)
    per_step = {k: float(np.median([w for w, _ in v])) / hp.rollout_size for k, v in update_s.items()}
    rows = summarize(times, per_step, block_steps * hp.n_envs)
    lora_u, full_u = update_s["lora"], update_s["full"]
    out: dict[str, Any] = {
        "task": task,
        "r": r,
        "n_envs": hp.n_envs,
        "block_steps": block_steps,
        "env_steps_per_block": block_steps * hp.n_envs,
        "rounds": rounds,
        "repeats": repeats,
        "steps_per_rollout": hp.rollout_size,
        "threads": threads,
        "machine": machine_note(info),
        "machine_info": info,
        "rows": rows,
        "update_s": {k: percentiles([w for w, _ in v]) for k, v in update_s.items()},
        "update_cpu_s": {k: percentiles([c for _, c in v]) for k, v in update_s.items()},
        # medians over repeats of the ratio within a repeat (LoRA and full ran back to back)
        "update_ratio_lora_vs_full": float(np.median([a[0] / b[0] for a, b in zip(lora_u, full_u, strict=True)])),
        "update_ratio_cpu": float(np.median([a[1] / b[1] for a, b in zip(lora_u, full_u, strict=True)])),
    }
    publish(out_md, "train", out)
    if show:
        print_summary(out)
    return out


_LABELS = {
    RAW: "raw sim (random actions, no policy)",
    "sb3": "SB3 rollout (torch policy per step, `VecNormalize`)",
    "numpy": "NumPy rollout (`RolloutPPO`, `LeanVecNormalize`)",
}


def _label(o: dict[str, Any], name: str) -> str:
    if name == RAW:
        return _LABELS[RAW]
    cfg, backend = name.split("-")
    return f"{'LoRA r' + str(o['r']) if cfg == 'lora' else 'full'}: {_LABELS[backend]}"


def _table(o: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """The header and rows of the throughput table."""
    header = [
        "rollout",
        "env-steps/s, median (range)",
        "x raw sim",
        "env-steps per CPU-second, median (range)",
        "x raw sim (CPU)",
        "training env-steps/s (rollout + update)",
    ]
    rows = []
    for name, row in o["rows"].items():
        fps, fcpu = row["fps_wall"], row["fps_cpu"]
        train = f"{row['train_fps']:,.0f}" if "train_fps" in row else ""
        rows.append(
            [
                _label(o, name),
                f"{fps['p50']:,.0f} ({fps['min']:,.0f}-{fps['max']:,.0f})",
                f"{row['ratio_wall']:.2f}x",
                f"{fcpu['p50']:,.0f} ({fcpu['min']:,.0f}-{fcpu['max']:,.0f})",
                f"{row['ratio_cpu']:.2f}x",
                train,
            ]
        )
    return header, rows


def _verdict(ratio: float) -> str:
    return "met" if ratio >= TARGET_ROLLOUT_RATIO else "MISSED"


def render_train(o: dict[str, Any]) -> str:
    """The markdown of the ``train`` section from the figures of :func:`bench_train`."""
    header, rows = _table(o)
    lora, full = o["rows"][row_name("lora", "numpy")], o["rows"][row_name("full", "numpy")]
    old = o["rows"][row_name("lora", "sb3")]
    u, uc = o["update_s"], o["update_cpu_s"]
    ok_u = o["update_ratio_lora_vs_full"] <= TARGET_UPDATE_RATIO
    ok_uc = o["update_ratio_cpu"] <= TARGET_UPDATE_RATIO
    lines = [
        "## Training throughput (`policylib bench train`)",
        "",
        f"Task `{o['task']}`, {o['n_envs']} envs, torch threads {o['threads']}. Machine: {o['machine']}.",
        f"Every row ran {o['rounds']} blocks of {o['env_steps_per_block']:,} env steps, interleaved in rotating "
        "order; a ratio is the median over rounds of the ratio to the raw-sim block of the same round. CPU seconds "
        "are this process's (all threads). Raw sim steps SB3's `DummyVecEnv` of the same envs.",
        "",
        *md_table(header, rows, "lrrrrr"),
        "",
        f"- LoRA NumPy rollout / raw sim = **{lora['ratio_wall']:.2f}x** wall clock, "
        f"**{lora['ratio_cpu']:.2f}x** per CPU-second (target >= {TARGET_ROLLOUT_RATIO:g}x: "
        f"{_verdict(lora['ratio_wall'])} / {_verdict(lora['ratio_cpu'])}); full: {full['ratio_wall']:.2f}x / "
        f"{full['ratio_cpu']:.2f}x; the SB3 rollout (LoRA): {old['ratio_wall']:.2f}x / {old['ratio_cpu']:.2f}x.",
        f"- One PPO update over {o['steps_per_rollout']:,} steps (median of {o['repeats']}, LoRA and full "
        f"alternating): LoRA {u['lora']['p50']:.2f} s ({uc['lora']['p50']:.2f} CPU-s), full {u['full']['p50']:.2f} s "
        f"({uc['full']['p50']:.2f} CPU-s); LoRA / full = **{o['update_ratio_lora_vs_full']:.2f}x** wall clock, "
        f"**{o['update_ratio_cpu']:.2f}x** CPU (target <= {TARGET_UPDATE_RATIO:g}x: "
        f"{'met' if ok_u else 'MISSED'} / {'met' if ok_uc else 'MISSED'}).",
        "- Where the rest of a rollout's time goes, and the levers tried: "
        "[performance-notes.md](performance-notes.md#training-rollouts).",
    ]
    return "\n".join(lines) + "\n"


def print_summary(o: dict[str, Any]) -> None:
    """Print the throughput table on the console."""
    header, rows = _table(o)
    print_table(f"training throughput, {o['task']}", header, rows, "lrrrrr", caption=o["machine"])
