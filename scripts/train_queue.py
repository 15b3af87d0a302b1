#!/usr/bin/env python3
"""Run the training plan (runs/plan.yaml) N at a time, resuming across sessions.

Each entry becomes `policylib finetune ... --out runs/<mode>[rank]/<task>-s<seed>`:
- a run with a final run.json (solved / budget_exhausted) is skipped;
- a run with a checkpoint is resumed (`--resume`);
- otherwise it starts fresh.
SIGINT/SIGTERM to this script is forwarded to the children, which checkpoint and stop.
Logs: runs/<...>.log (git-ignored).
"""

from __future__ import annotations

import argparse
import json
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plan", default=str(REPO / "runs" / "plan.yaml"))
    ap.add_argument("--parallel", type=int, default=None)
    ap.add_argument("--dry-run", action="store_true")
    args = ap.parse_args()
    plan = yaml.safe_load(Path(args.plan).read_text())
    base = resolve_base(plan["base"])
    parallel = args.parallel or plan.get("parallel", 2)
    todo = [e for e in plan["runs"] if state(run_dir(e)) != "done"]
    for e in plan["runs"]:
        print(f"{state(run_dir(e)):7s} {run_dir(e).relative_to(REPO)}", flush=True)
    if args.dry_run:
        return 0
    if any(e["mode"] != "scratch" for e in todo) and not Path(base).is_file():
        print(f"base {base} does not exist yet; train it first", file=sys.stderr)
        return 2
    running: list[tuple[subprocess.Popen, dict]] = []
    stopping = False

    def stop(signum, frame):
        nonlocal stopping
        stopping = True
        for p, _ in running:
            p.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    while (todo or running) and not (stopping and not running):
        while todo and len(running) < parallel and not stopping:
            e = todo.pop(0)
            d = run_dir(e)
            d.parent.mkdir(parents=True, exist_ok=True)
            log = open(d.with_suffix(".log"), "a")
            p = subprocess.Popen(command(e, base, state(d) == "resume"), stdout=log, stderr=log, cwd=REPO)
            print(f"started {d.relative_to(REPO)} (pid {p.pid})", flush=True)
            running.append((p, e))
        time.sleep(5)
        for p, e in list(running):
            if p.poll() is not None:
                running.remove((p, e))
                print(f"finished {run_dir(e).relative_to(REPO)}: exit {p.returncode}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
