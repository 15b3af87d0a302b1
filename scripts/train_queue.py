#!/usr/bin/env python3
"""Run the training plan (runs/plan.yaml) N at a time, resuming across sessions.

Each entry becomes `policylib finetune ... --out runs/<mode>[rank]/<task>-s<seed>`:
- a run with a final run.json (solved / budget_exhausted) is skipped;
- a run with a checkpoint is resumed (`--resume`);
- otherwise it starts fresh.
SIGINT/SIGTERM to this script is forwarded to the children, which checkpoint and stop.
Logs: runs/<...>.log (git-ignored).

The plan is re-read whenever a slot may be free, so editing plan.yaml (order, new runs,
``parallel``) takes effect without a restart; ``parallel: 0`` lets running trainings finish
and starts no new ones (an idle machine for benchmarks). Trainings of the plan that are already running (started
by an earlier queue or by hand; found by their ``--out`` and their run-directory lock) are
adopted: counted against ``parallel``, never started twice, and stopped with the queue.
A run that this queue started and that ended unfinished is not restarted by it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def run_dir(e: dict) -> Path:
    sub = f"lora{e['rank']}" if e["mode"] == "lora" else e["mode"]
    return REPO / "runs" / sub / f"{e['task']}-s{e['seed']}"


def state(d: Path) -> str:
    rec = d / "run.json"
    if rec.exists() and json.loads(rec.read_text()).get("status") in ("solved", "budget_exhausted"):
        return "done"
    resumable = (d / "checkpoints" / "latest.json").exists() or (d / "resume" / "state.json").exists()
    return "resume" if resumable else "new"


def command(e: dict, base: str, resume: bool) -> list[str]:
    cmd = [sys.executable, "-m", "policylib.cli", "finetune", "--task", e["task"], "--mode", e["mode"],
           "--seed", str(e["seed"]), "--out", str(run_dir(e)), "--threads", "1",
           "--max-timesteps", str(e.get("max_timesteps", 2_000_000))]
    if e["mode"] != "scratch":
        cmd += ["--base", base]
    if e["mode"] == "lora":
        cmd += ["--rank", str(e["rank"])]
    return cmd + (["--resume"] if resume else [])


def resolve_base(ref: str) -> str:
    """A base file path: a path in the repo, or a digest resolved in the shipped library's store."""
    if ref.startswith("sha256:"):
        sys.path.insert(0, str(REPO))
        from adapters_store import Store

        return str(Store(REPO / "policylib" / "library" / "store").path(ref))
    return str(REPO / ref)


def trainings_running() -> dict[Path, int]:
    """Run directories of ``policylib`` trainings running on this machine -> their pid.

    Found from /proc command lines (``--out DIR``), so trainings started by an earlier queue
    (or by hand) are seen too; each training also locks its directory (``.lock``).
    """
    found: dict[Path, int] = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "policylib.cli" not in argv and not any(a.endswith("/policylib") for a in argv[:2]):
            continue
        if "--out" in argv and argv.index("--out") + 1 < len(argv):
            found[Path(argv[argv.index("--out") + 1]).resolve()] = int(proc.name)
    return found


def busy(d: Path, running: dict[Path, int]) -> bool:
    sys.path.insert(0, str(REPO))
    from policylib.training import run_dir_busy

    return d.resolve() in running or run_dir_busy(d)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().split(") ", 1)[1][0] != "Z"  # a zombie has finished
    except (OSError, IndexError):
        return False


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plan", default=str(REPO / "runs" / "plan.yaml"))
    ap.add_argument("--parallel", type=int, default=None)
    ap.add_argument("--dry-run", action="store_true")
    args = ap.parse_args()
    plan_path = Path(args.plan)
    plan = yaml.safe_load(plan_path.read_text())
    base = resolve_base(plan["base"])
    parallel = args.parallel if args.parallel is not None else int(plan.get("parallel", 2))
    elsewhere = trainings_running()
    for e in plan["runs"]:
        d = run_dir(e)
        st = "running" if busy(d, elsewhere) else state(d)
        print(f"{st:7s} {d.relative_to(REPO)}", flush=True)
    if args.dry_run:
        return 0
    ours: list[tuple[subprocess.Popen, dict]] = []
    adopted: dict[Path, int] = {}  # trainings of the plan that this queue did not start
    ended: set[Path] = set()  # started by this queue and ended unfinished (error or signal): not restarted
    stopping = False

    def stop(signum, frame):
        nonlocal stopping
        stopping = True
        for p, _ in ours:
            p.send_signal(signal.SIGTERM)
        for pid in adopted.values():
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    while True:
        # the plan is re-read whenever a slot may be free: edits to plan.yaml apply without a restart
        try:
            plan = yaml.safe_load(plan_path.read_text())
        except (OSError, yaml.YAMLError) as err:
            print(f"cannot re-read {plan_path} ({err}); keeping the previous plan", flush=True)
        if args.parallel is None:  # `parallel: 0` in the plan holds new starts (e.g. for an idle benchmark)
            new = int(plan.get("parallel", 2))
            if new != parallel:
                print(f"parallel {parallel} -> {new} (plan.yaml)", flush=True)
                parallel = new
        mine = {run_dir(e).resolve() for _, e in ours}
        elsewhere = trainings_running()
        for e in plan["runs"]:
            d = run_dir(e).resolve()
            if d in elsewhere and d not in mine and d not in adopted:
                adopted[d] = elsewhere[d]
                print(f"adopted {run_dir(e).relative_to(REPO)} (pid {elsewhere[d]}, started elsewhere)", flush=True)
        for d, pid in list(adopted.items()):
            if not alive(pid):
                del adopted[d]
                print(f"finished {d.relative_to(REPO)} (adopted)", flush=True)
        todo = [e for e in plan["runs"] if state(run_dir(e)) != "done" and not busy(run_dir(e), elsewhere)
                and run_dir(e).resolve() not in ended]
        if stopping and not ours and not adopted:
            break
        if not stopping and not todo and not ours and not adopted:
            break
        while todo and len(ours) + len(adopted) < parallel and not stopping:
            e = todo.pop(0)
            d = run_dir(e)
            d.parent.mkdir(parents=True, exist_ok=True)
            log = open(d.with_suffix(".log"), "a")
            p = subprocess.Popen(command(e, base, state(d) == "resume"), stdout=log, stderr=log, cwd=REPO)
            print(f"started {d.relative_to(REPO)} (pid {p.pid})", flush=True)
            ours.append((p, e))
        time.sleep(5)
        for p, e in list(ours):
            if p.poll() is not None:
                ours.remove((p, e))
                if state(run_dir(e)) != "done":
                    ended.add(run_dir(e).resolve())  # e.g. a crash: look at its log before rerunning it
                print(f"finished {run_dir(e).relative_to(REPO)}: exit {p.returncode}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
