"""Push a freshly trained adapter to a running robot (what ``policylib push`` does).

The adapter (a safetensors file written by ``policylib finetune``) is sent to
``policylib/<robot>/adapters/add`` with its sha256; the robot verifies it against the base
it serves, stores it under the task and caches it, then acknowledges the digest. The
task is selectable from then on (``policylib-supervisor select TASK``).

::

    python examples/trainer_push.py runs/lora8/window-open-v3-s0/adapter.actor.safetensors --task window-open-v3
    python examples/trainer_push.py adapter.safetensors --task push-v3 --robot arm2 --connect tcp/10.0.0.5:7447
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from policylib import push_adapter
from policylib.errors import PolicylibError
from policylib.serve import DEFAULT_ENDPOINT, DEFAULT_ROBOT, client_config


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="trainer_push", description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, help="adapter file (safetensors)")
    p.add_argument("--task", required=True, help="task name to store the adapter under")
    p.add_argument("--robot", default=DEFAULT_ROBOT, help="robot id (default robot0)")
    p.add_argument(
        "--connect",
        "-e",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--mode",
        choices=["peer", "client"],
        default=None,
        help="zenoh session mode (default: the --zenoh-config file's mode, else peer)",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the acknowledgement")
    args = p.parse_args(argv)
    conf = client_config(args.connect, mode=args.mode, config_file=args.zenoh_config)
    try:
        digest = push_adapter(args.file, args.task, args.robot, conf, timeout=args.timeout)
    except (PolicylibError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(digest)
    return 0


if __name__ == "__main__":
    sys.exit(main())
