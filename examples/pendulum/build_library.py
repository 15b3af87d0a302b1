"""Build the Pendulum example library: ``library.json`` and ``store/`` beside this file.

Reproduce it (a few minutes on one core; the adapters are trained by ``policylib finetune --env``)::

    python examples/pendulum/train_base.py --out RUNS/base
    policylib import-base RUNS/base/pendulum.zip --vecnormalize RUNS/base/vecnormalize.pkl \\
        --family examples/pendulum/family.json --task pendulum-g9.81 --out RUNS/base/base.safetensors
    for g in 6 9.81 12; do
      policylib finetune --base RUNS/base/base.safetensors --task pendulum-g$g \\
        --env Pendulum-v1 --env-kwargs g=$g --success-return -250 --success-threshold 0.8 \\
        --rank 8 --max-timesteps 200000 --eval-every 16384 --eval-episodes 30 \\
        --hyperparams examples/pendulum/ppo.yml --out RUNS/g$g
    done
    # g = 14 needs a new swing-up: rank 12, a larger budget
    policylib finetune --base RUNS/base/base.safetensors --task pendulum-g14 \\
        --env Pendulum-v1 --env-kwargs g=14 --success-return -250 --success-threshold 0.8 \\
        --rank 12 --lora-alpha 24 --max-timesteps 400000 --eval-every 32768 --eval-episodes 30 \\
        --hyperparams examples/pendulum/ppo.yml --out RUNS/g14
    python examples/pendulum/build_library.py --base RUNS/base/base.safetensors RUNS/g6 RUNS/g9.81 RUNS/g12 RUNS/g14
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from adapters_store import Store
from policylib.family import family_of
from policylib.files.artifacts import load_base

HERE = Path(__file__).resolve().parent
#: The example's success criterion: an episode succeeds when its return is at least this,
SUCCESS_RETURN = -250.0
#: and an adapter reaches the bar when this share of its evaluation episodes succeed.
SUCCESS_BAR = 0.8


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", type=Path, required=True, help="the imported base (base.safetensors)")
    p.add_argument("runs", type=Path, nargs="+", help="finetune run directories")
    p.add_argument("--out", type=Path, default=HERE / "library")
    args = p.parse_args()
    base = load_base(args.base)
    store = Store(args.out / "store")
    store.add_base(args.base)
    tasks = {}
    for run in args.runs:
        rec = json.loads((run / "run.json").read_text())
        adapter = run / "adapter.actor.safetensors"
        res = store.add_adapter(adapter.read_bytes(), rec["task"], source=adapter.name)
        fe = rec["final_eval"] or {}
        env = rec["config"]["env"]
        tasks[rec["task"]] = {
            "adapter": str(res.digest),
            "r": rec["lora_config"]["r"],
            "env": {"id": env["id"], "kwargs": env["kwargs"]},
            "eval_success": fe.get("success_rate"),
            "eval_episodes": fe.get("episodes"),
            "wilson95": fe.get("wilson95"),
            "mean_return": fe.get("mean_return"),
            "reached_bar": rec["timesteps_to_success"] is not None,
            "timesteps": rec["timesteps"],
            "train_seconds": rec["train_seconds"],
        }
    listing = {
        "family": family_of(base.meta).to_meta(),
        "base": {
            "digest": base.digest,
            "task": base.meta.get("task"),
            "size_bytes": base.size,
            "obs_dim": base.meta["obs_dim"],
            "act_dim": base.meta["act_dim"],
            "net_arch": base.meta["net_arch"],
            "timesteps": base.meta.get("timesteps"),
        },
        "success": {
            "criterion": f"episode return >= {SUCCESS_RETURN:g}",
            "success_return": SUCCESS_RETURN,
            "bar": SUCCESS_BAR,
            "bar_means": "share of the evaluation episodes that succeed",
        },
        "success_bar": SUCCESS_BAR,
        "tasks": dict(sorted(tasks.items())),
    }
    (args.out / "library.json").write_text(json.dumps(listing, indent=1) + "\n")


if __name__ == "__main__":
    main()
